"""Loading PPO agents without un-pickling (issue 14): crafted model folders are refused and
their payload never runs; trained agents load and act exactly as before."""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from controllers.ppo import load_agent, make_model, make_vec_env, save_agent
from controllers.ppo.agent import controller_from_model
from controllers.ppo.config import make_train_config, resolve_env_config
from controllers.ppo.data import TripSeedWrapper
from controllers.ppo.extractors import feature_scales
from controllers.ppo.persistence import (
    LEGACY_MODEL_FORMAT,
    MODEL_JSON,
    MODEL_ZIP,
    convert_legacy_model,
    load_checkpoint,
    save_checkpoint,
)
from controllers.ppo.safe_zip import UnsafeModelError
from controllers.registry import make

TINY = {"route": {"length_m": 600.0}}


class _Payload:
    """Un-pickling this creates ``marker`` (what an attacker's code would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').close()",))


def _payload(marker: Path) -> bytes:
    return pickle.dumps(_Payload(marker))


def _obs(n: int = 20, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((n, 5, 14)) * feature_scales()).astype(np.float32)


def _trained(policy: str = "mlp") -> tuple[PPO, object]:
    cfg = resolve_env_config(TINY)
    model = make_model(policy, make_vec_env(cfg, seed=0), seed=0, lr=3e-3, n_steps=8)
    model.learn(16)  # two updates: not the initial weights
    return model, cfg


def _rewrite_entry(zip_path: Path, name: str, content: bytes) -> None:
    with zipfile.ZipFile(zip_path) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    entries[name] = content
    with zipfile.ZipFile(zip_path, "w") as z:
        for n, c in entries.items():
            z.writestr(n, c)


def test_the_payload_is_real(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    pickle.loads(_payload(marker))  # what un-pickling the crafted entry would do
    assert marker.exists()


def test_crafted_data_entry_is_refused_and_does_not_run(tmp_path: Path) -> None:
    model, cfg = _trained()
    mdir = save_agent(model, tmp_path / "evil", cfg, "mlp")
    marker = tmp_path / "pwned"
    data = {"format": "sleepcruise-ppo-zip/1", "num_timesteps": 16,
            "policy_class": {":type:": "<class 'type'>",
                             ":serialized:": base64.b64encode(_payload(marker)).decode()}}
    _rewrite_entry(mdir / MODEL_ZIP, "data", json.dumps(data).encode())
    zip_name = str(mdir / MODEL_ZIP)
    with pytest.raises(UnsafeModelError, match="serialized") as err:
        load_agent(mdir, cfg)
    assert zip_name in str(err.value) and "policy_class" in str(err.value)
    # through the registry spec too (what `ppo-mlp:DIR` on the CLI does)
    with pytest.raises(ValueError, match="refusing to load") as err:
        make(f"ppo-mlp:{mdir}")
    assert zip_name in str(err.value)
    assert not marker.exists()
    # sb3's own loader would have run it: the crafted file is a real attack
    with pytest.raises(KeyError):  # it un-pickles `data` first, then misses sb3's fields
        PPO.load(mdir / MODEL_ZIP)
    assert marker.exists()


def test_crafted_tensor_entry_is_refused_and_does_not_run(tmp_path: Path) -> None:
    model, cfg = _trained()
    mdir = save_agent(model, tmp_path / "evil", cfg, "mlp")
    marker = tmp_path / "pwned"
    buf = io.BytesIO()
    torch.save({"weight": _Payload(marker)}, buf)
    _rewrite_entry(mdir / MODEL_ZIP, "policy.pth", buf.getvalue())
    with pytest.raises(UnsafeModelError, match="'policy.pth' entry is not plain tensors") as err:
        load_agent(mdir, cfg)
    assert str(mdir / MODEL_ZIP) in str(err.value)
    assert not marker.exists()


def test_extra_entries_and_non_zips_are_refused(tmp_path: Path) -> None:
    model, cfg = _trained()
    mdir = save_agent(model, tmp_path / "m", cfg, "mlp")
    _rewrite_entry(mdir / MODEL_ZIP, "evil.pkl", b"x")
    with pytest.raises(UnsafeModelError, match=r"unexpected entries \['evil.pkl'\]"):
        load_agent(mdir, cfg)
    (mdir / MODEL_ZIP).write_bytes(b"not a zip")
    with pytest.raises(UnsafeModelError, match="not a readable zip"):
        load_agent(mdir, cfg)


def _legacy_folder(model: PPO, cfg, mdir: Path, marker: Path | None = None) -> Path:
    """A model folder as the code before safe loading wrote it (sb3 zip, format /1)."""
    mdir = save_agent(model, mdir, cfg, "mlp",
                      {"train_config": make_train_config("mlp", env_config=cfg, lr=3e-3,
                                                         n_steps=8).model_dump(mode="json")})
    model.save(mdir / MODEL_ZIP)
    meta = json.loads((mdir / MODEL_JSON).read_text())
    meta["format"] = LEGACY_MODEL_FORMAT
    (mdir / MODEL_JSON).write_text(json.dumps(meta))
    if marker is not None:  # poison its (never read) pickled data entry
        with zipfile.ZipFile(mdir / MODEL_ZIP) as z:
            data = json.loads(z.read("data"))
        data["policy_class"][":serialized:"] = base64.b64encode(_payload(marker)).decode()
        _rewrite_entry(mdir / MODEL_ZIP, "data", json.dumps(data).encode())
    return mdir


def test_legacy_models_are_refused_and_convert_without_unpickling(tmp_path: Path) -> None:
    model, cfg = _trained()
    marker = tmp_path / "pwned"
    mdir = _legacy_folder(model, cfg, tmp_path / "old", marker)
    with pytest.raises(UnsafeModelError, match="convert_legacy_model") as err:
        load_agent(mdir, cfg)
    assert str(mdir / MODEL_JSON) in str(err.value)
    # a legacy zip behind a model.json claiming the new format: refused by its data entry
    meta = json.loads((mdir / MODEL_JSON).read_text())
    (mdir / MODEL_JSON).write_text(json.dumps({**meta, "format": "sleepcruise-ppo/2"}))
    with pytest.raises(UnsafeModelError, match="serialized"):
        load_agent(mdir, cfg)
    (mdir / MODEL_JSON).write_text(json.dumps(meta))
    convert_legacy_model(mdir)
    assert not marker.exists()
    before = controller_from_model(model, cfg, "mlp")
    after = load_agent(mdir, cfg)
    obs = _obs()
    assert [before.act(o, {}) for o in obs] == [after.act(o, {}) for o in obs]
    assert not marker.exists()


@pytest.mark.parametrize("policy", ["lstm", "transformer", "mlp"])
def test_loaded_agent_acts_as_sb3_load_did(policy: str, tmp_path: Path) -> None:
    """The safe loader and sb3's PPO.load (the code before, on a trusted file) give the same
    weights and the same actions."""
    model, cfg = _trained(policy)
    model.save(tmp_path / "sb3.zip")
    old = controller_from_model(PPO.load(tmp_path / "sb3.zip"), cfg, policy)
    new = load_agent(save_agent(model, tmp_path / "m", cfg, policy), cfg, policy=policy)
    obs = _obs()
    assert [old.act(o, {}) for o in obs] == [new.act(o, {}) for o in obs]
    sd_old, sd_new = old.model.policy.state_dict(), new.model.policy.state_dict()
    assert sd_old.keys() == sd_new.keys()
    for k in sd_old:
        torch.testing.assert_close(sd_old[k], sd_new[k], rtol=0, atol=0)
    assert new.model.num_timesteps == 16


def test_checkpoint_round_trip_restores_weights_optimiser_counters_and_trip_draw(
        tmp_path: Path) -> None:
    tcfg = make_train_config("mlp", env_config=TINY, n_steps=8, data_regime="pool",
                             pool_size=10, seed=4)
    env = make_vec_env(tcfg.env_config, 1, "pool", tcfg.pool_seeds(), tcfg.seed)
    model = make_model("mlp", env, seed=4, n_steps=8)
    model.learn(40)
    zip_path = save_checkpoint(model, tmp_path, 5, keep=2)
    expected = TripSeedWrapper(env.envs[0].unwrapped, "pool", pool=tcfg.pool_seeds())
    expected.set_rng_state(env.env_method("rng_state")[0])
    next_trip = expected.draw_trip_seed()

    env2 = make_vec_env(tcfg.env_config, 1, "pool", tcfg.pool_seeds(), tcfg.seed)
    loaded = load_checkpoint(zip_path, env2, tcfg)
    assert loaded.num_timesteps == model.num_timesteps == 40
    assert loaded._n_updates == model._n_updates
    assert list(loaded.ep_info_buffer) == [
        {"r": float(e["r"]), "l": int(e["l"]), "t": float(e["t"])} for e in model.ep_info_buffer]
    for k, v in model.policy.state_dict().items():
        torch.testing.assert_close(loaded.policy.state_dict()[k], v, rtol=0, atol=0)
    o_old, o_new = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    assert o_old["param_groups"] == o_new["param_groups"]
    for i, st in o_old["state"].items():
        for name, t in st.items():
            torch.testing.assert_close(o_new["state"][i][name], t, rtol=0, atol=0)
    # the first reset of the resumed run continues the stored trip draw
    env2.reset()
    assert env2.reset_infos[0]["trip_seed"] == next_trip
