"""Hostile model folders cannot exhaust memory, block or recurse: zip bombs (declared and
actual sizes), corrupt archives, links and special files, unbounded stored configs and
``low_level`` chains that loop are each refused with one line naming the file; the shipped
agents load and act as a plain read of their tensors does."""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import threading
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from controllers.ppo import persistence, safe_zip
from controllers.ppo.agent import load_agent
from controllers.ppo.config import make_train_config
from controllers.ppo.extractors import feature_scales
from controllers.ppo.model import model_from_config
from controllers.ppo.persistence import MODEL_JSON, MODEL_ZIP, build_model, read_train_config
from controllers.ppo.safe_zip import DATA, OPTIMIZER, POLICY, UnsafeModelError
from envs.config import ConfigError

AGENTS = Path(__file__).resolve().parents[1] / "controllers" / "ppo" / "agents"
PAPER = AGENTS / "lstm-paper"


def _copy(tmp_path: Path, name: str = "agent") -> Path:
    """A copy of the shipped lstm paper agent (its run folder) under ``tmp_path``."""
    return Path(shutil.copytree(PAPER, tmp_path / name))


def _meta_path(folder: Path) -> Path:
    return folder / "model" / MODEL_JSON


def _edit_meta(folder: Path, **train_config: Any) -> None:
    path = _meta_path(folder)
    meta = json.loads(path.read_text())
    for key, value in train_config.items():
        meta["train_config"][key] = value
        if key == "low_level":
            meta["low_level"] = value
    path.write_text(json.dumps(meta))


def _entries(folder: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(folder / "model" / MODEL_ZIP) as z:
        return {n: z.read(n) for n in z.namelist()}


def _write_zip(path: Path, entries: list[tuple[str, bytes]],
               method: int = zipfile.ZIP_DEFLATED) -> None:
    with zipfile.ZipFile(path, "w", method) as z:
        for name, content in entries:
            z.writestr(name, content)


def _tiny_pth() -> bytes:
    buf = io.BytesIO()
    torch.save({"w": torch.zeros(2)}, buf)
    return buf.getvalue()


def _one_line(err: pytest.ExceptionInfo, *words: str) -> str:
    msg = str(err.value)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


@pytest.fixture
def small_caps(monkeypatch: pytest.MonkeyPatch) -> None:
    """Caps of a 1000-parameter network with a 1000-byte margin (bombs at small scale)."""
    monkeypatch.setattr(safe_zip, "MAX_PARAMETERS", 1000)
    monkeypatch.setattr(safe_zip, "SERIALIZATION_MARGIN_BYTES", 1000)


# ----------------------------------------------------------------------------- the caps
def test_the_cap_is_the_largest_network_the_config_allows() -> None:
    """P = the most distinct float32 values of any policy's state dict at history_length 64
    (the bound), over policy × shared extractor × action type: the formula meets it exactly."""
    counts = []
    for policy in ("lstm", "transformer", "mlp"):
        for share in (True, False):
            for action in ("continuous", "discrete"):
                cfg = make_train_config({"policy": policy, "share_features_extractor": share,
                                         "env_config": {"history_length": 64,
                                                        "action_type": action}})
                state = build_model(cfg).policy.state_dict()
                distinct = {t.untyped_storage().data_ptr(): t.numel() for t in state.values()}
                counts.append(sum(distinct.values()))
    assert max(counts) == safe_zip.largest_parameter_count()
    caps = safe_zip.entry_caps()
    p = safe_zip.largest_parameter_count()
    assert caps[POLICY] == 4 * p + safe_zip.SERIALIZATION_MARGIN_BYTES
    assert caps[OPTIMIZER] == 8 * p + safe_zip.SERIALIZATION_MARGIN_BYTES
    for name, size in ((n, len(c)) for n, c in _entries(AGENTS / "transformer-paper").items()):
        assert size <= caps[name]  # the largest shipped agent fits with room


def test_a_zeros_bomb_is_refused_by_its_declared_size(tmp_path: Path, small_caps: None) -> None:
    folder = _copy(tmp_path)
    bomb = b"\0" * (4 * 1024 * 1024)  # 4 MiB of zeros: a ~4 kB deflated entry
    _write_zip(folder / "model" / MODEL_ZIP, [(DATA, _entries(PAPER)[DATA]), (POLICY, bomb),
                                               (OPTIMIZER, _tiny_pth())])
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_ZIP, "'policy.pth' entry declares 4194304 bytes uncompressed",
              "allowed at most 5000")


def test_a_zeros_bomb_whose_header_lies_is_refused(tmp_path: Path, small_caps: None) -> None:
    """The central directory declares 100 bytes for 4 MiB of zeros: the stream stops at the
    declared size and the archive is refused as corrupt, never inflated past the cap."""
    folder = _copy(tmp_path)
    path = folder / "model" / MODEL_ZIP
    _write_zip(path, [(DATA, _entries(PAPER)[DATA]), (POLICY, b"\0" * (4 * 1024 * 1024)),
                      (OPTIMIZER, _tiny_pth())])
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(POLICY)
    central = raw.index(b"PK\x01\x02")
    while True:  # find the central directory record of policy.pth
        name_len = struct.unpack_from("<H", raw, central + 28)[0]
        if bytes(raw[central + 46:central + 46 + name_len]) == POLICY.encode():
            break
        central = raw.index(b"PK\x01\x02", central + 4)
    struct.pack_into("<I", raw, central + 24, 100)  # uncompressed size
    struct.pack_into("<I", raw, info.header_offset + 22, 100)  # the local header's too
    path.write_bytes(bytes(raw))
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_ZIP, "'policy.pth' entry is corrupt")


def test_the_read_is_streamed_and_stops_at_the_cap() -> None:
    class Endless(io.RawIOBase):
        read_bytes = 0

        def readable(self) -> bool:
            return True

        def read(self, n: int = -1) -> bytes:
            n = 1 << 20 if n is None or n < 0 else n
            self.read_bytes += n
            return b"\0" * n

    stream = Endless()
    assert safe_zip._read_capped(stream, 3000) is None
    assert stream.read_bytes == 3001
    assert safe_zip._read_capped(io.BytesIO(b"x" * 3000), 3000) == b"x" * 3000


def test_a_model_zip_over_the_cap_is_refused_before_parsing(tmp_path: Path,
                                                            small_caps: None) -> None:
    folder = _copy(tmp_path)  # its 3 MB zip is far over the small caps
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_ZIP, "the model zip is", f"allowed at most {safe_zip.max_zip_bytes()}")


@pytest.mark.parametrize("entries, says", [
    ([(DATA, b"{}")] + [(f"e{i}", b"") for i in range(9)], "holds 10 entries; allowed at most 8"),
    ([(DATA, b"{}"), (DATA, b"{}"), (POLICY, b"")], "entries ['data'] more than once"),
])
def test_too_many_or_repeated_entries_are_refused(tmp_path: Path, entries: list,
                                                  says: str) -> None:
    folder = _copy(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns of a duplicate name
        _write_zip(folder / "model" / MODEL_ZIP, entries)
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_ZIP, says)


def test_other_compression_methods_are_refused(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    entries = _entries(PAPER)
    _write_zip(folder / "model" / MODEL_ZIP, list(entries.items()), zipfile.ZIP_LZMA)
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, "compression method 14", "allowed: stored, deflated")


def test_a_compressed_record_inside_a_pth_entry_is_refused(tmp_path: Path) -> None:
    """torch's reader would inflate it past the entry's cap."""
    folder = _copy(tmp_path)
    entries = _entries(PAPER)
    with zipfile.ZipFile(io.BytesIO(entries[POLICY])) as inner:
        records = [(n, inner.read(n)) for n in inner.namelist()]
    repacked = io.BytesIO()
    _write_zip(repacked, records, zipfile.ZIP_DEFLATED)  # type: ignore[arg-type]
    entries[POLICY] = repacked.getvalue()
    _write_zip(folder / "model" / MODEL_ZIP, list(entries.items()))
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, "'policy.pth' entry has compressed record")


# ----------------------------------------------------------------------------- corrupt zips
def test_a_bad_crc_is_refused(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    path = folder / "model" / MODEL_ZIP
    entries = _entries(PAPER)
    _write_zip(path, list(entries.items()), zipfile.ZIP_STORED)  # flip a byte, not the stream
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(POLICY)
    raw[info.header_offset + 30 + len(POLICY) + len(info.extra) + 5000] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_ZIP, "'policy.pth' entry is corrupt", "CRC")


@pytest.mark.parametrize("keep", [0.5, 0.999])
def test_a_truncated_zip_is_refused(tmp_path: Path, keep: float) -> None:
    folder = _copy(tmp_path)
    path = folder / "model" / MODEL_ZIP
    raw = path.read_bytes()
    path.write_bytes(raw[:int(len(raw) * keep)])
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_ZIP, "not a readable zip file")


# ----------------------------------------------------------------------------- special files
def _load_in_thread(folder: Path, timeout_s: float = 20.0) -> BaseException | None:
    """The exception load_agent raised; fails the test if it blocked."""
    out: list[BaseException | None] = []

    def run() -> None:
        try:
            load_agent(folder)
            out.append(None)
        except BaseException as err:  # noqa: BLE001  # handed to the test
            out.append(err)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout_s)
    assert not worker.is_alive(), "loading blocked"
    return out[0]


@pytest.mark.parametrize("name", [MODEL_JSON, MODEL_ZIP])
def test_a_symlink_as_a_model_file_is_refused(tmp_path: Path, name: str) -> None:
    folder = _copy(tmp_path)
    link = folder / "model" / name
    link.unlink()
    link.symlink_to(PAPER / "model" / name)
    err = _load_in_thread(folder)
    assert isinstance(err, UnsafeModelError) and "\n" not in str(err)
    assert f"the {'model zip' if name == MODEL_ZIP else name} is a symbolic link" in str(err)
    assert str(link) in str(err)


def test_a_symlink_to_a_proc_file_is_refused_without_reading_it(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    link = _meta_path(folder)
    link.unlink()
    link.symlink_to("/proc/self/pagemap" if os.path.exists("/proc/self/pagemap") else "/dev/zero")
    err = _load_in_thread(folder)
    assert isinstance(err, UnsafeModelError) and "is a symbolic link" in str(err)


def test_a_fifo_as_model_json_is_refused_without_blocking(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    fifo = _meta_path(folder)
    fifo.unlink()
    os.mkfifo(fifo)
    err = _load_in_thread(folder)
    assert isinstance(err, UnsafeModelError) and "\n" not in str(err)
    assert "not a regular file" in str(err) and str(fifo) in str(err)


def test_a_fifo_as_train_json_is_refused_without_blocking(tmp_path: Path) -> None:
    os.mkfifo(tmp_path / "train.json")
    with pytest.raises(UnsafeModelError, match="not a regular file"):
        read_train_config(tmp_path)


def test_a_model_json_over_its_cap_is_refused(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    folder = _copy(tmp_path)
    size = _meta_path(folder).stat().st_size
    monkeypatch.setattr(persistence, "read_json_file",
                        lambda p, kind: safe_zip.read_json_file(p, kind, max_bytes=size - 1))
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_JSON, f"is {size} bytes; allowed at most {size - 1}")


def test_deeply_nested_json_is_refused(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    _meta_path(folder).write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_JSON, "nested too deeply")


# ----------------------------------------------------------------------------- stored config
@pytest.mark.parametrize("field, value, allowed", [
    ("n_envs", 1e8, "n_envs <= 256"),
    ("n_steps", 10**9, "n_steps <= 10000"),
    ("n_epochs", 10**7, "n_epochs <= 1000"),
    ("batch_size", 10**8, "batch_size <= 65536"),
    ("iterations", 10**12, "iterations <= 10000000"),
])
def test_an_unbounded_stored_config_is_refused_fast(tmp_path: Path, field: str, value: Any,
                                                    allowed: str) -> None:
    folder = _copy(tmp_path)
    _edit_meta(folder, **{field: value})
    start = time.perf_counter()
    with pytest.raises(ConfigError) as err:
        load_agent(folder)
    assert time.perf_counter() - start < 5.0
    _one_line(err, str(_meta_path(folder)), f"{field} = ", allowed)


def test_a_rollout_too_large_for_memory_is_refused(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    _edit_meta(folder, n_steps=10_000, n_envs=256)
    with pytest.raises(ConfigError, match=r"n_steps \* n_envs = 10000 \* 256 = 2560000: "
                                          "allowed at most 65536"):
        load_agent(folder)


# ----------------------------------------------------------------------------- low-level chains
def test_a_low_level_naming_its_own_folder_is_refused(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    _edit_meta(folder, low_level=f"ppo-lstm:{folder}")
    start = time.perf_counter()
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    assert time.perf_counter() - start < 10.0
    model = str(folder.resolve() / "model")
    _one_line(err, f"low_level chain {model!r} -> {model!r} refers back")


def test_a_low_level_cycle_a_b_a_is_refused(tmp_path: Path) -> None:
    a, b = _copy(tmp_path, "a"), _copy(tmp_path, "b")
    _edit_meta(a, low_level=f"ppo-lstm:{b}")
    _edit_meta(b, low_level=f"ppo-lstm:{a}")
    with pytest.raises(UnsafeModelError) as err:
        load_agent(a)
    ma, mb = (str(f.resolve() / "model") for f in (a, b))
    _one_line(err, f"low_level chain {ma!r} -> {mb!r} -> {ma!r} refers back")


def test_a_low_level_chain_deeper_than_the_limit_is_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(persistence, "MAX_LOW_LEVEL_DEPTH", 2)
    folders = [_copy(tmp_path, f"a{i}") for i in range(3)]
    for upper, lower in zip(folders, folders[1:], strict=False):
        _edit_meta(upper, low_level=f"ppo-lstm:{lower}")
    _edit_meta(folders[-1], low_level="mpc-osqp")
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folders[0])
    _one_line(err, "holds more than 2 agents", str(folders[2].resolve() / "model"))


def test_an_agent_over_an_agent_over_the_mpc_still_loads(tmp_path: Path) -> None:
    upper, lower = _copy(tmp_path, "upper"), _copy(tmp_path, "lower")
    _edit_meta(lower, low_level="mpc-osqp")
    _edit_meta(upper, low_level=f"ppo-lstm:{lower}")
    agent = load_agent(upper)
    assert agent.low_level() is not None


def test_the_cli_refuses_a_hostile_agent_in_one_line_exit_2(tmp_path: Path) -> None:
    from toolkit import cli

    folder = _copy(tmp_path)
    _edit_meta(folder, low_level=f"ppo-lstm:{folder}")
    r = CliRunner().invoke(cli.app, ["evaluate", "--controllers", f"ppo-lstm:{folder}",
                                     "--settings", "0", "--seeds", "0",
                                     "--out", str(tmp_path / "out")], prog_name="sleepcruise")
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2, r.output
    assert len(lines) == 1 and lines[0].startswith("error:") and "refers back" in lines[0]


# ----------------------------------------------------------------------------- shipped agents
def _obs(n: int = 16, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((n, 5, 14)) * feature_scales() * 1.5).astype(np.float32)


@pytest.mark.parametrize("name", ["lstm-paper", "transformer-paper", "lstm-gen",
                                  "transformer-gen"])
def test_shipped_agents_act_as_a_plain_read_of_their_tensors(name: str) -> None:
    """The capped, checked read gives the weights a plain ``zipfile`` + ``torch.load`` gives
    (the read before the caps): the same levels on every observation."""
    folder = AGENTS / name
    agent = load_agent(folder)
    meta = json.loads(_meta_path(folder).read_text())
    plain = model_from_config(make_train_config(meta["train_config"]),
                              persistence.spaces_env(make_train_config(
                                  meta["train_config"]).env_config))
    with zipfile.ZipFile(folder / "model" / MODEL_ZIP) as z:
        state = torch.load(io.BytesIO(z.read(POLICY)), weights_only=True)
    plain.policy.load_state_dict(state)
    plain.policy.set_training_mode(False)
    from controllers.ppo.agent import PPOController

    reference = PPOController(plain, {**meta, "low_level": None})
    assert [agent.act(o, {}) for o in _obs()] == [reference.act(o, {}) for o in _obs()]
    obs = torch.as_tensor(_obs())
    with torch.no_grad():  # before the clip to levels: the Gaussian's mean and the value
        outputs = [(p.get_distribution(obs).distribution.mean, p.predict_values(obs))
                   for p in (agent.model.policy, plain.policy)]
    for got, want in zip(outputs[0], outputs[1], strict=True):
        assert torch.equal(got, want)
    assert float(outputs[0][1].std()) > 0  # the observations exercise the network


@pytest.mark.parametrize("key, value", [("observation_shape", 5), ("state_fields", "m_max"),
                                        ("train_config", [1]), ("low_level", 3)])
def test_model_json_fields_of_the_wrong_type_are_one_line(tmp_path: Path, key: str,
                                                          value: Any) -> None:
    folder = _copy(tmp_path)
    meta = json.loads(_meta_path(folder).read_text())
    meta[key] = value
    _meta_path(folder).write_text(json.dumps(meta))
    with pytest.raises(ValueError) as err:
        load_agent(folder)
    _one_line(err, MODEL_JSON, f"{key} = {value!r}", "allowed:")


def test_data_counters_that_are_not_numbers_are_refused(tmp_path: Path) -> None:
    folder = _copy(tmp_path)
    entries = _entries(PAPER)
    data = json.loads(entries[DATA])
    data["ep_info_buffer"] = [1, 2]
    entries[DATA] = json.dumps(data).encode()
    _write_zip(folder / "model" / MODEL_ZIP, list(entries.items()))
    with pytest.raises(UnsafeModelError) as err:
        load_agent(folder)
    _one_line(err, MODEL_ZIP, "counters are not numbers")
