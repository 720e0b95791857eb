"""The conventions users bring from gymnasium and stable-baselines3: render_mode and metadata,
``gym.make`` by id (gymnasium's ``module:id`` form needs no import first), SB3's
``make_vec_env`` by id, ``RecordVideo``, the ``sleepcruise`` facade and controller plugins
registered through the ``sleepcruise.controllers`` entry-point group."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sleepcruise
from controllers import registry
from envs.gym.env import SleepCruiseEnv

ROOT = Path(__file__).resolve().parents[1]
SHORT = {"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}}  # 3 sections


def test_render_mode_is_accepted_as_gymnasium_defines_it() -> None:
    assert SleepCruiseEnv.metadata["render_modes"] == ["rgb_array", "human"]
    assert SleepCruiseEnv.metadata["render_fps"] > 0
    for mode in (None, "rgb_array", "human"):
        assert SleepCruiseEnv(SHORT, render_mode=mode).render_mode == mode
    with pytest.raises(ValueError, match=r"render_mode = 'ansi': allowed None, 'rgb_array'"):
        SleepCruiseEnv(SHORT, render_mode="ansi")
    env = SleepCruiseEnv(SHORT)  # no render mode: render() draws nothing
    env.reset(seed=0)
    assert env.render() is None


def test_gymnasium_env_checker_passes_with_every_render_mode() -> None:
    import matplotlib

    matplotlib.use("Agg")
    from gymnasium.utils.env_checker import check_env

    env = gym.make("SleepCruise-v0", config=SHORT, render_mode="rgb_array")
    check_env(env.unwrapped)  # with a spec it also builds the env in each other render mode


def test_make_vec_env_by_id() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    vec = make_vec_env("SleepCruise-v0", n_envs=2, seed=3, env_kwargs={"config": SHORT})
    obs = vec.reset()
    assert obs.shape == (2, 5, 14)
    obs, reward, done, info = vec.step(np.array([[4.0], [6.0]], dtype=np.float32))
    assert obs.shape == (2, 5, 14) and reward.shape == (2,) and not done.any()
    assert info[0]["level"] == 4.0 and info[1]["level"] == 6.0
    assert vec.get_attr("render_mode") == ["rgb_array", "rgb_array"]  # SB3's default
    frames = vec.env_method("render")
    assert all(f.shape == (384, 768, 3) and f.dtype == np.uint8 for f in frames)
    vec.close()


def _fresh_python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_gym_make_by_id_without_importing_envs_first() -> None:
    result = _fresh_python(
        """
        import sys
        import gymnasium as gym
        assert "envs" not in sys.modules and "sleepcruise" not in sys.modules
        env = gym.make("sleepcruise:SleepCruise-v0",
                       config={"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}})
        obs, info = env.reset(seed=7)
        obs, r, term, trunc, info = env.step([4.0])
        assert obs.shape == (5, 14) and info["section"] == 0
        env2 = gym.make("SleepCruise-v0")  # registered now, by the bare id
        print("ok", type(env.unwrapped).__name__, env2.spec.id)
        """
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ok SleepCruiseEnv SleepCruise-v0" in result.stdout


def test_record_video_writes_a_video_of_each_step(tmp_path) -> None:
    import imageio.v2 as imageio
    import moviepy  # noqa: F401  (RecordVideo needs it; the dev extra installs it)
    from gymnasium.wrappers import RecordVideo

    env = gym.make("SleepCruise-v0", config=SHORT, render_mode="rgb_array")
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda _: True,
                      disable_logger=True)
    env.reset(seed=1)
    steps, done = 0, False
    while not done:
        _, _, term, trunc, _ = env.step([1.0])  # gentle: no wake-up ends the episode early
        steps, done = steps + 1, term or trunc
    env.close()
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
    assert steps == 3  # the route's three sections
    # one frame at the reset and one per step, at render_fps
    reader = imageio.get_reader(videos[0])
    assert reader.count_frames() == steps + 1
    assert reader.get_meta_data()["fps"] == pytest.approx(SleepCruiseEnv.metadata["render_fps"])


def test_human_mode_does_not_block_or_crash_headless() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = SleepCruiseEnv(SHORT, render_mode="human")
    n_before = len(plt.get_fignums())
    env.reset(seed=2)
    out = env.step([5.0])
    assert env.render() is None and out[0].shape == (5, 14)
    assert len(plt.get_fignums()) == n_before + 1  # one window, reused every step
    env.step([5.0])
    assert len(plt.get_fignums()) == n_before + 1
    env.close()
    assert len(plt.get_fignums()) == n_before


def test_sleepcruise_facade_exports_the_public_api() -> None:
    for name in sleepcruise.__all__:
        assert getattr(sleepcruise, name) is not None, name
    from analysis.stats import controller_summary
    from controllers.episode import run_episode
    from envs.config import EnvConfig
    from toolkit.runner import run_comparison

    assert sleepcruise.EnvConfig is EnvConfig and sleepcruise.run_episode is run_episode
    assert sleepcruise.run_comparison is run_comparison
    assert sleepcruise.controller_summary is controller_summary
    assert sleepcruise.make_controller is registry.make
    env = sleepcruise.make(config=SHORT)
    assert isinstance(env.unwrapped, sleepcruise.SleepCruiseEnv)
    episode = sleepcruise.run_episode(sleepcruise.make_controller("actn:5"), env, seed=4)
    assert episode.sections == 3 and episode.truncated
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        sleepcruise.nope  # noqa: B018


def test_no_project_module_imports_the_facade() -> None:
    offenders = []
    for pkg in ("envs", "controllers", "analysis", "toolkit", "paper_repro"):
        for path in (ROOT / pkg).rglob("*.py"):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                words = line.strip().split()
                if len(words) >= 2 and words[0] in ("import", "from"):
                    if words[1].split(".")[0] == "sleepcruise":
                        offenders.append(f"{path.relative_to(ROOT)}:{n}")
    assert not offenders


# --- controllers registered by an installed package's entry point ---------------------------
def _fake_distribution(root: Path, entry_points: str, module_code: str = "") -> None:
    """A tiny installed distribution on ``root``: a module and a dist-info with entry points."""
    (root / "sc_plugin_demo.py").write_text(textwrap.dedent(module_code))
    info = root / "sc_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: sc-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))


@pytest.fixture
def fresh_registry(monkeypatch, tmp_path):
    """The registry as in a new process, with ``tmp_path`` on sys.path."""
    monkeypatch.setattr(registry, "_REGISTRY", {})
    monkeypatch.setattr(registry, "_BUILTINS_DONE", False)
    monkeypatch.setattr(registry, "_PLUGINS_LOADED", False)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("sc_plugin_demo", None)


PLUGIN = """
    from controllers.baselines import FixedLevel
    from controllers.registry import register

    def make_half(arg, options):
        '''half a level: half:6 drives at level 3'''
        return FixedLevel(float(arg) / 2.0)

    def make_twice(arg, options):
        return FixedLevel(min(2.0 * float(arg), 10.0))

    register("twice", make_twice, "twice a level (registered on import)")
"""


def test_entry_point_controllers_appear_in_the_registry(fresh_registry) -> None:
    _fake_distribution(
        fresh_registry,
        """
        [sleepcruise.controllers]
        half = sc_plugin_demo:make_half
        demo-module = sc_plugin_demo
        """,
        PLUGIN,
    )
    names = registry.available()  # first use of the registry loads the entry points
    assert names["half"] == "half a level: half:6 drives at level 3"
    assert "twice" in names and "actn" in names
    ctrl = registry.make("H=half:6")
    assert ctrl.act(np.zeros((5, 14)), {}) == 3.0 and ctrl.label == "H"
    assert registry.make("twice:4").act(np.zeros((5, 14)), {}) == 8.0


def test_a_broken_plugin_is_named_in_the_error(fresh_registry) -> None:
    _fake_distribution(
        fresh_registry,
        """
        [sleepcruise.controllers]
        broken = sc_plugin_missing_module:factory
        """,
    )
    with pytest.raises(ValueError, match=r"entry point 'broken' = 'sc_plugin_missing_module:"
                       r"factory' \(group 'sleepcruise.controllers', from sc-plugin-demo\)"):
        registry.make("actn:3")
