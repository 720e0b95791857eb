"""Peak memory of loading the shipped ``ppo-lstm:paper`` agent vs refusing hostile copies of it
(docs/robustness.md, "Hostile model files"): one fresh process per case, its peak resident
memory from ``resource.getrusage(RUSAGE_SELF).ru_maxrss``.

    PYTHONPATH=. python tests/hostile_model_memory.py
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "controllers" / "ppo" / "agents" / "lstm-paper"
GIB = 1024**3

PROBE = """
import resource, sys, time
t0 = time.perf_counter()
from controllers.registry import make
try:
    make(sys.argv[1])
    outcome = "loaded"
except Exception as err:
    outcome = f"{type(err).__name__}: {str(err).splitlines()[0][:150]}"
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(f"{peak:.0f}\\t{time.perf_counter() - t0:.1f}\\t{outcome}")
"""


def _copy(tmp: Path, name: str) -> Path:
    return Path(shutil.copytree(PAPER, tmp / name))


def _zeros_bomb(folder: Path, size_bytes: int) -> None:
    """``policy.pth`` replaced by ``size_bytes`` zeros, deflated (1 GiB: ~1 MB)."""
    path = folder / "model" / "model.zip"
    with zipfile.ZipFile(PAPER / "model" / "model.zip") as z:
        entries = {n: z.read(n) for n in z.namelist()}
    block = b"\0" * (16 * 1024 * 1024)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("data", entries["data"])
        with z.open("policy.pth", "w", force_zip64=True) as f:
            for _ in range(size_bytes // len(block)):
                f.write(block)
        z.writestr("policy.optimizer.pth", entries["policy.optimizer.pth"])


def _lying_bomb(folder: Path) -> None:
    """A 1 GiB zeros bomb whose headers declare 1 MB (the stream must stop at the cap)."""
    _zeros_bomb(folder, GIB)
    path = folder / "model" / "model.zip"
    raw = bytearray(path.read_bytes())
    at = raw.index(b"PK\x01\x02")  # the central directory's records
    while raw[at + 46:at + 46 + len("policy.pth")] != b"policy.pth":
        at = raw.index(b"PK\x01\x02", at + 4)
    struct.pack_into("<I", raw, at + 24, 1_000_000)  # its uncompressed size (< 2 GiB: no zip64)
    path.write_bytes(bytes(raw))


def _stored_config(folder: Path, **fields: object) -> None:
    path = folder / "model" / "model.json"
    meta = json.loads(path.read_text())
    meta["train_config"].update(fields)
    if "low_level" in fields:
        meta["low_level"] = fields["low_level"]
    path.write_text(json.dumps(meta))


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="hostile-models-"))
    try:
        cases: list[tuple[str, str]] = [("valid: ppo-lstm:paper (shipped)", "ppo-lstm:paper")]
        for label, size in (("1 GiB of zeros as policy.pth", GIB),
                            ("6 GiB of zeros as policy.pth", 6 * GIB)):
            folder = _copy(tmp, f"bomb{size // GIB}")
            _zeros_bomb(folder, size)
            mb = (folder / "model" / "model.zip").stat().st_size / 1e6
            cases.append((f"{label} ({mb:.1f} MB zip)", f"ppo-lstm:{folder}"))
        folder = _copy(tmp, "lying")
        _lying_bomb(folder)
        cases.append(("1 GiB of zeros declared as 1 MB", f"ppo-lstm:{folder}"))
        for field, value in (("n_envs", 1e8), ("n_steps", 10**9)):
            folder = _copy(tmp, field)
            _stored_config(folder, **{field: value})
            cases.append((f"train_config.{field} = {value:g}", f"ppo-lstm:{folder}"))
        folder = _copy(tmp, "self")
        _stored_config(folder, low_level=f"ppo-lstm:{folder}")
        cases.append(("low_level names its own folder", f"ppo-lstm:{folder}"))
        folder = _copy(tmp, "fifo")
        (folder / "model" / "model.json").unlink()
        os.mkfifo(folder / "model" / "model.json")
        cases.append(("model.json is a FIFO", f"ppo-lstm:{folder}"))
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        print("case\tpeak MiB\ts\toutcome")
        for label, spec in cases:
            out = subprocess.run([sys.executable, "-c", PROBE, spec], capture_output=True,
                                 text=True, env=env, timeout=600, cwd=tmp)
            line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr[-300:]
            print(f"{label}\t{line}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
