"""Bad input is refused at the boundary, before work starts, with one clear message.

Each class of bad input, through the Python API: sizes beyond the limits (config fields, route
and map files), non-finite numbers, silent coercions (strings, bools, floats for ints),
absurd map values, unreadable files, bad env.step actions, repeated controller-spec keys.
A property test checks the other side: any config the validation accepts builds an env that
drives a section without NaN.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import envs  # noqa: F401  (registers SleepCruise-v0)
from controllers.registry import make as make_controller
from controllers.registry import parse_spec
from envs import limits as L
from envs.config import (
    ConfigError,
    EnvConfig,
    load_config_file,
    make_env_config,
)
from envs.gym.env import SleepCruiseEnv
from envs.maps.mapfile import load_map, load_route, route_to_dict
from envs.maps.planner import plan_route
from envs.maps.town07 import generate_town07_map
from envs.vehicle.profiles import INTENDED, get_profile

SHORT = {"route": {"length_m": 600.0, "checkpoint_spacing_m": 300.0}}


def _config_error(message_parts: tuple[str, ...], **overrides: Any) -> str:
    with pytest.raises(ConfigError) as err:
        make_env_config(**overrides)
    msg = str(err.value)
    for part in message_parts:
        assert part in msg, (part, msg)
    return msg


# --- sizes: every size-like field has an upper bound the message states ---------------------


@pytest.mark.parametrize(
    ("override", "parts"),
    [
        ({"sim__max_section_time_s": 1e9}, ("sim.max_section_time_s = 1000000000.0", "3600")),
        ({"sim__dt_s": 1e-9}, ("sim.dt_s = 1e-09", "[0.001, 0.1]")),
        ({"route__length_m": 1e12}, ("route.length_m = 1000000000000.0", "100000")),
        ({"route__checkpoint_spacing_m": 1e7}, ("route.checkpoint_spacing_m", "10000")),
        ({"traffic__max_vehicles": 10**6}, ("traffic.max_vehicles = 1000000", "[0, 64]")),
        ({"history_length": 10**6}, ("history_length = 1000000", "[1, 64]")),
        ({"traffic__signal_green_s": [10.0, 1e9]}, ("traffic.signal_green_s", "600")),
        ({"traffic__conflict_wait_s": [1.0, 1e12]}, ("traffic.conflict_wait_s", "600")),
        ({"traffic__time_headway_s": [1.0, 1e6]}, ("traffic.time_headway_s", "10")),
        ({"vehicle__sprung_mass_kg": 1e30}, ("vehicle.sprung_mass_kg", "5000")),
        ({"vehicle__tyre_stiffness_npm": 1e300}, ("vehicle.tyre_stiffness_npm", "1e+07")),
        ({"sleep__vdv_window_s": 1e9}, ("sleep.vdv_window_s", "600")),
        ({"map__map_seed": 2**80}, ("map.map_seed", str(L.SEED_MAX))),
        ({"route__route_seed": -1}, ("route.route_seed = -1",)),
    ],
)
def test_size_fields_have_stated_upper_bounds(override, parts):
    _config_error(parts, **override)


def test_map_path_without_file_kind_is_refused_not_ignored():
    _config_error(("map.path = 'my.json' with map.kind = 'town07'", "ignored"), map__path="my.json")
    _config_error(("map.path is required",), map__kind="file")


def test_tick_budget_of_a_section_is_bounded():
    # each bound alone is fine; together they would need 3.6 M ticks of buffer per section
    msg = _config_error(
        ("sim.max_section_time_s / sim.dt_s", "3600000 ticks", str(L.MAX_SECTION_TICKS)),
        sim={"dt_s": 0.001, "max_section_time_s": 3600.0},
    )
    assert msg.count("\n") == 1  # one line for the one problem
    make_env_config(sim={"dt_s": 0.01, "max_section_time_s": 3600.0})  # 360 000 ticks: fine


def _numeric_fields(model: type, prefix: str = ""):
    """(dotted name, FieldInfo, annotation) of every numeric leaf field of a config model."""
    from pydantic import BaseModel

    for name, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            yield from _numeric_fields(ann, f"{prefix}{name}.")
        elif ann in (int, float, int | None, float | None):
            yield f"{prefix}{name}", info, ann


def _bounds(info) -> tuple[Any, Any, bool, bool]:
    import annotated_types as at

    lo = hi = None
    lo_open = hi_open = False
    for m in info.metadata:
        if isinstance(m, at.Gt):
            lo, lo_open = m.gt, True
        elif isinstance(m, at.Ge):
            lo = m.ge
        elif isinstance(m, at.Lt):
            hi, hi_open = m.lt, True
        elif isinstance(m, at.Le):
            hi = m.le
    return lo, hi, lo_open, hi_open


def _section_models(model: type) -> list[type]:
    from pydantic import BaseModel

    out = [model]
    for info in model.model_fields.values():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _section_models(ann)
    return out


@pytest.mark.parametrize("model", _section_models(EnvConfig), ids=lambda m: m.__name__)
def test_every_config_section_is_strict_and_finite(model):
    assert model.model_config.get("strict") is True
    assert model.model_config.get("allow_inf_nan") is False
    assert model.model_config.get("extra") == "forbid"


def test_every_numeric_config_field_is_bounded_on_both_sides():
    unbounded = [n for n, info, _ in _numeric_fields(EnvConfig) if None in _bounds(info)[:2]]
    assert unbounded == []


# --- non-finite numbers are refused everywhere ---------------------------------------------


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
@pytest.mark.parametrize(
    "field",
    [
        "sim__max_section_time_s",
        "sim__dt_s",
        "route__length_m",
        "traffic__density_veh_per_km",
        "vehicle__sprung_mass_kg",
        "wrist__stiffness_npm",
        "sleep__threshold_mps2",
        "reward__rise_rate",
    ],
)
def test_non_finite_numbers_are_refused(field, bad):
    dotted = field.replace("__", ".")
    msg = _config_error((f"{dotted} = {bad!r}", "finite number"), **{field: bad})
    assert "None" not in msg


def test_non_finite_in_a_range_pair_names_the_element():
    _config_error(
        ("traffic.max_accel_mps2[1] = nan", "finite"), traffic__max_accel_mps2=[1, math.nan]
    )


def test_non_finite_in_json_and_toml_config_files(tmp_path: Path):
    js = tmp_path / "c.json"
    js.write_text('{"sim": {"max_section_time_s": Infinity}}')
    with pytest.raises(ConfigError, match=r"sim\.max_section_time_s = inf: expected a finite"):
        make_env_config(load_config_file(js))
    tm = tmp_path / "c.toml"
    tm.write_text("[wrist]\nmass_kg = nan\n")
    with pytest.raises(ConfigError, match=r"wrist\.mass_kg = nan: expected a finite"):
        make_env_config(load_config_file(tm))


# --- strict types: no silent coercion -------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "parts"),
    [
        ({"history_length": "5"}, ("history_length = '5'", "expected an integer, got str")),
        ({"history_length": 5.0}, ("history_length = 5.0", "expected an integer, got float")),
        ({"history_length": True}, ("history_length = True", "expected an integer, got bool")),
        ({"record_ticks": "yes"}, ("record_ticks = 'yes'", "expected true or false, got str")),
        ({"record_ticks": 1}, ("record_ticks = 1", "expected true or false, got int")),
        ({"wrist__mass_kg": True}, ("wrist.mass_kg = True", "expected a number, got bool")),
        ({"wrist__mass_kg": "0.4"}, ("wrist.mass_kg = '0.4'", "expected a number, got str")),
        ({"route__route_seed": "3"}, ("route.route_seed = '3'", "expected an integer")),
        ({"traffic__setting_index": True}, ("traffic.setting_index = True", "integer")),
        ({"traffic__time_headway_s": ["1", 2]}, ("traffic.time_headway_s[0] = '1'", "number")),
        ({"sleep__signal": 1}, ("sleep.signal = 1",)),
        ({"autopilot__profile": 3}, ("autopilot.profile = 3", "expected a string")),
    ],
)
def test_no_silent_coercion(override, parts):
    _config_error(parts, **override)


def test_strict_types_through_env_and_gym_make():
    with pytest.raises(ConfigError, match=r"history_length = '5'"):
        SleepCruiseEnv(SHORT, history_length="5")
    with pytest.raises(ConfigError, match=r"record_ticks = 'yes'"):
        gym.make("SleepCruise-v0", config=SHORT, record_ticks="yes")


def test_json_config_keeps_loading_ints_for_floats(tmp_path: Path):
    path = tmp_path / "c.json"
    path.write_text(
        json.dumps(
            {
                "route": {"length_m": 1200, "checkpoint_spacing_m": 300},
                "traffic": {"time_headway_s": [1, 2], "density_veh_per_km": 5},
                "history_length": 4,
                "record_ticks": True,
            }
        )
    )
    cfg = make_env_config(load_config_file(path))
    assert cfg.route.length_m == 1200.0 and isinstance(cfg.route.length_m, float)
    assert cfg.traffic.time_headway_s == (1.0, 2.0)
    path.write_text(json.dumps({"history_length": True}))
    with pytest.raises(ConfigError, match="history_length = True: expected an integer, got bool"):
        make_env_config(load_config_file(path))


def test_numpy_scalars_and_model_round_trip_are_accepted():
    cfg = make_env_config(
        {"history_length": np.int64(3), "sim": {"dt_s": np.float64(0.02)}},
        record_ticks=np.bool_(True),
    )
    assert cfg.history_length == 3 and cfg.sim.dt_s == 0.02 and cfg.record_ticks is True
    assert make_env_config(cfg.model_dump()) == cfg
    assert make_env_config(cfg.model_dump(mode="json")) == cfg  # a manifest's config
    assert EnvConfig.model_validate_json(cfg.model_dump_json()) == cfg


def test_config_file_binary_and_wrong_top_level(tmp_path: Path):
    binary = tmp_path / "c.json"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff")
    with pytest.raises(ConfigError, match=r"config file .*c\.json.* is not UTF-8 text"):
        load_config_file(binary)
    listed = tmp_path / "l.json"
    listed.write_text("[1, 2]")
    with pytest.raises(ConfigError, match=r"top level is a list"):
        load_config_file(listed)


# --- env.step actions -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def continuous_env():
    env = SleepCruiseEnv(SHORT)
    env.reset(seed=1)
    return env


@pytest.fixture(scope="module")
def discrete_env():
    env = SleepCruiseEnv(SHORT, action_type="discrete")
    env.reset(seed=1)
    return env


BAD_ACTIONS = [
    "3",
    b"3",
    True,
    np.bool_(False),
    None,
    ["3"],
    [True],
    np.array([True]),
    np.array(["3"]),
    1 + 2j,
    object(),
    {"level": 3},
]


@pytest.mark.parametrize("action", BAD_ACTIONS, ids=repr)
@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_bad_action_type_refused_naming_action_and_range(kind, action, request):
    env = request.getfixturevalue(f"{kind}_env")
    with pytest.raises(ValueError) as err:
        env.step(action)
    msg = str(err.value)
    assert msg.startswith("action = ")
    assert ("integers 0..10" if kind == "discrete" else "[0, 10]") in msg


@pytest.mark.parametrize(
    "action",
    [
        3,
        3.0,
        np.float32(3.0),
        np.float64(3.0),
        np.int64(3),
        [3.0],
        np.array([3.0], np.float32),
        np.array(3),
        np.array([3], np.int64),
    ],
    ids=repr,
)
@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_numbers_and_one_element_arrays_stay_accepted(action_type, action):
    env = SleepCruiseEnv(SHORT, action_type=action_type)
    env.reset(seed=2)
    obs, r, *_, info = env.step(action)
    assert info["level"] == 3.0 and np.all(np.isfinite(obs)) and np.isfinite(r)


def test_discrete_action_out_of_range_and_several_values_refused(discrete_env, continuous_env):
    with pytest.raises(ValueError, match=r"action = 11: allowed integers 0..10"):
        discrete_env.step(11)
    with pytest.raises(ValueError, match=r"one number .* got 2 values"):
        continuous_env.step([1.0, 2.0])
    with pytest.raises(ValueError, match="NaN/inf"):
        continuous_env.step(np.array([np.inf], np.float32))


# --- controller specs -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "key"),
    [
        ("mpc-osqp:level=5,level=8", "level"),
        ("actn:level=3,level=4", "level"),
        ("rand:discrete=true,discrete=false", "discrete"),
        ("mpc-osqp:horizon=5, horizon=6", "horizon"),
    ],
)
def test_repeated_spec_keys_are_refused_naming_the_key(spec, key):
    for parse in (parse_spec, make_controller):
        with pytest.raises(ValueError) as err:
            parse(spec)
        msg = str(err.value)
        assert f"option {key!r} is given twice" in msg and spec in msg


def test_distinct_spec_keys_still_parse():
    assert parse_spec("mpc-osqp:level=5,horizon=6") == (
        "mpc-osqp",
        None,
        {"level": "5", "horizon": "6"},
    )


# --- map files: physical bounds, non-finite values, unreadable files -------------------------

TRIANGLE = {
    "format": "sleepcruise-map",
    "version": 1,
    "name": "triangle",
    "nodes": [
        {"id": 0, "x_m": 0.0, "y_m": 0.0, "control": "stop"},
        {"id": 1, "x_m": 200.0, "y_m": 0.0, "control": "none"},
        {"id": 2, "x_m": 100.0, "y_m": 160.0, "control": "yield"},
    ],
    "edges": [
        {"id": 0, "u": 0, "v": 1, "lanes": 1, "speed_limit_mph": 25},
        {"id": 1, "u": 1, "v": 2, "lanes": 2, "speed_limit_mps": 15.0, "bulge_m": 5.0},
        {"id": 2, "u": 2, "v": 0, "lanes": 1, "speed_limit_mps": 12.0},
    ],
}


def _map_file(tmp_path: Path, edit=None, text: str | None = None) -> Path:
    data = json.loads(json.dumps(TRIANGLE))
    if edit is not None:
        edit(data)
    path = tmp_path / "map.json"
    path.write_text(text if text is not None else json.dumps(data))
    return path


def _set(where: tuple, value: Any):
    def edit(d):
        node = d
        for k in where[:-1]:
            node = node[k]
        node[where[-1]] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "parts"),
    [
        (
            _set(("edges", 1, "speed_limit_mps"), 1e300),
            ("edges[1].speed_limit_mps = 1e+300", "(0, 70] m/s"),
        ),
        (_set(("edges", 0, "speed_limit_mph"), 1e300), ("edges[0].speed_limit_mph", "156.5")),
        (_set(("edges", 2, "speed_limit_mps"), 71.0), ("edges[2].speed_limit_mps = 71.0", "70")),
        (_set(("nodes", 1, "x_m"), 1e300), ("nodes[1].x_m = 1e+300", "1e+06")),
        (_set(("nodes", 1, "x_m"), True), ("nodes[1].x_m = True", "finite number")),
        (_set(("edges", 0, "id"), 2**100), ("edges[0].id", "magnitude")),
        (_set(("name",), 5), ("name = 5", "string")),
    ],
)
def test_absurd_map_values_are_refused(tmp_path: Path, edit, parts):
    path = _map_file(tmp_path, edit)
    with pytest.raises(ConfigError) as err:
        load_map(path)
    msg = str(err.value)
    assert str(path) in msg
    for part in parts:
        assert part in msg, (part, msg)


def test_tight_arc_below_minimum_turn_radius_is_refused(tmp_path: Path):
    # nodes 4 m apart, sagitta 1.9 m: radius (4 + 3.61)/3.8 = 2.0 m < 3 m
    data = json.loads(json.dumps(TRIANGLE))
    data["nodes"][1]["x_m"] = 4.0
    data["nodes"][2].update(x_m=2.0, y_m=3.0)
    data["edges"][0]["bulge_m"] = 1.9
    path = _map_file(tmp_path, text=json.dumps(data))
    with pytest.raises(ConfigError, match=r"edges\[0\]\.bulge_m = 1\.9: the arc's radius 2\.0"):
        load_map(path)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_json_numbers_in_a_map_are_refused(tmp_path: Path, literal):
    text = json.dumps(TRIANGLE).replace('"speed_limit_mps": 12.0', f'"speed_limit_mps": {literal}')
    path = _map_file(tmp_path, text=text)
    with pytest.raises(ConfigError, match=r"edges\[2\]\.speed_limit_mps = .*finite"):
        load_map(path)


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (b"\x00\x01\x02\xff\xfe binary", "is not UTF-8 text"),
        (b"\xef\xbb\xbfnot json at all", "is not valid JSON"),
        (b"[" * 100_000, "nested too deeply"),
        (b"[1, 2, 3]", "expected a JSON object"),
    ],
)
def test_unreadable_map_file_names_the_file(tmp_path: Path, content, fragment):
    path = tmp_path / "weird.bin"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as err:
        load_map(path)
    assert f"map file {str(path)!r}" in str(err.value) and fragment in str(err.value)


def test_missing_or_directory_map_file_names_the_file(tmp_path: Path):
    with pytest.raises(ConfigError, match=r"map file .*nope\.json.* does not exist"):
        load_map(tmp_path / "nope.json")
    with pytest.raises(ConfigError, match=r"map file .* is not a file"):
        load_map(tmp_path)


def test_bad_map_file_is_refused_through_the_env(tmp_path: Path):
    path = _map_file(tmp_path, _set(("edges", 1, "speed_limit_mps"), 1e300))
    env = SleepCruiseEnv({**SHORT, "map": {"kind": "file", "path": str(path)}})
    with pytest.raises(ConfigError, match=r"map file .*edges\[1\]\.speed_limit_mps = 1e\+300"):
        env.reset(seed=0)
    good = _map_file(tmp_path)
    env = SleepCruiseEnv({**SHORT, "map": {"kind": "file", "path": str(good)}})
    obs, _ = env.reset(seed=0)
    obs, r, *_ = env.step([5.0])
    assert np.all(np.isfinite(obs)) and np.isfinite(r)


# --- route files: the config's bounds, physical bounds --------------------------------------


@pytest.fixture(scope="module")
def route_dict() -> dict:
    route = plan_route(generate_town07_map(7), np.random.default_rng(3), 1000.0, 250.0)
    return json.loads(json.dumps(route_to_dict(route)))


def _route_file(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "route.json"
    path.write_text(json.dumps(data))
    return path


def _one_segment_route(length_m: float, **seg: Any) -> dict:
    segment = {
        "s_start_m": 0.0,
        "length_m": length_m,
        "curvature_1pm": 0.0,
        "speed_limit_mps": 13.0,
        "lanes": 1,
        **seg,
    }
    return {
        "format": "sleepcruise-route",
        "version": 1,
        "segments": [segment],
        "junctions": [],
        "checkpoints_m": [0.0, length_m],
    }


@pytest.mark.parametrize(
    ("data", "parts"),
    [
        (_one_segment_route(1e12), ("segments[0].length_m = 1000000000000.0", "100000")),
        (
            _one_segment_route(500.0, curvature_1pm=1e300),
            ("segments[0].curvature_1pm", "0.333333", "3 m"),
        ),
        (_one_segment_route(500.0, curvature_1pm=-0.5), ("segments[0].curvature_1pm = -0.5",)),
        (
            _one_segment_route(500.0, speed_limit_mps=1e300),
            ("segments[0].speed_limit_mps = 1e+300", "70"),
        ),
        (_one_segment_route(500.0, lanes=True), ("segments[0].lanes = True", "integer")),
    ],
)
def test_absurd_route_file_values_are_refused(tmp_path: Path, data, parts):
    path = _route_file(tmp_path, data)
    with pytest.raises(ConfigError) as err:
        load_route(path)
    msg = str(err.value)
    assert str(path) in msg
    for part in parts:
        assert part in msg, (part, msg)


def test_route_file_cannot_bypass_the_route_length_limit(tmp_path: Path):
    # 20 segments of 10 km each: every segment is fine, the 200 km route is not
    seg = [
        {
            "s_start_m": 1e4 * k,
            "length_m": 1e4,
            "curvature_1pm": 0.0,
            "speed_limit_mps": 13.0,
            "lanes": 1,
        }
        for k in range(20)
    ]
    data = {**_one_segment_route(2e5), "segments": seg}
    with pytest.raises(ConfigError, match=r"length_m = 200000\.0: .*allowed at most 100000 m"):
        load_route(_route_file(tmp_path, data))


def test_route_file_section_count_and_spacing_are_bounded(tmp_path: Path):
    many = _one_segment_route(50_000.0)
    many["checkpoints_m"] = [float(x) for x in np.linspace(0.0, 50_000.0, 5002)]
    with pytest.raises(ConfigError, match=r"checkpoints_m: 5002 entries, allowed at most 2001"):
        load_route(_route_file(tmp_path, many))
    tiny = _one_segment_route(500.0)
    tiny["checkpoints_m"] = [0.0, 1e-9, 500.0]
    with pytest.raises(
        ConfigError, match=r"checkpoints_m\[1\] = 1e-09: sections must be at least 1 m"
    ):
        load_route(_route_file(tmp_path, tiny))


def test_non_finite_route_file_values(tmp_path: Path, route_dict):
    text = json.dumps(route_dict)
    key = f'"curvature_1pm": {json.dumps(route_dict["segments"][1]["curvature_1pm"])}'
    assert key in text
    path = tmp_path / "r.json"
    path.write_text(text.replace(key, '"curvature_1pm": NaN', 1))
    with pytest.raises(ConfigError, match=r"segments\[1\]\.curvature_1pm = nan: expected a finite"):
        load_route(path)


def test_bad_route_file_is_refused_through_the_env(tmp_path: Path, route_dict):
    path = _route_file(tmp_path, _one_segment_route(1e12))
    env = SleepCruiseEnv({**SHORT, "route": {"path": str(path)}})
    with pytest.raises(ConfigError, match=r"route file .*segments\[0\]\.length_m"):
        env.reset(seed=0)
    good = _route_file(tmp_path, route_dict)
    env = SleepCruiseEnv({"route": {"path": str(good)}})
    obs, info = env.reset(seed=0)
    assert info["route_length_m"] == pytest.approx(1000.0)


# --- profile files ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("edit", "parts"),
    [
        ({"speed_factor": [1.0, 1e300]}, ("speed_factor[1] = 1e+300", "less than or equal to 2")),
        ({"max_accel_mps2": [0.5, True]}, ("max_accel_mps2[1] = True", "expected a number")),
        ({"politeness": ["0.5", 0.0]}, ("politeness[0] = '0.5'", "expected a number")),
        ({"lane_change_duration_s": [6.0, 1e9]}, ("lane_change_duration_s[1]", "30")),
    ],
)
def test_bad_profile_file_values(tmp_path: Path, edit, parts):
    data = {**INTENDED.model_dump(), "name": "mine", **edit}
    path = tmp_path / "p.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError) as err:
        get_profile(str(path))
    msg = str(err.value)
    assert f"autopilot.profile = {str(path)!r}" in msg
    for part in parts:
        assert part in msg, (part, msg)


def test_non_finite_and_binary_profile_files(tmp_path: Path):
    path = tmp_path / "p.json"
    path.write_text(
        json.dumps({**INTENDED.model_dump(), "name": "x"}).replace("2.0, 0.8", "Infinity, 0.8")
    )
    with pytest.raises(ConfigError, match=r"time_headway_s\[0\] = inf: expected a finite number"):
        get_profile(str(path))
    path.write_bytes(b"\xff\xd8\xff\xe0 jpeg")
    with pytest.raises(ConfigError, match=r"profile file .*p\.json.* is not UTF-8"):
        get_profile(str(path))


# --- property: whatever validation accepts, the env can drive --------------------------------

#: Fields the property test leaves at their defaults (they only choose seeds or would make a
#: single example slow); every other numeric field is drawn from its whole allowed range.
_FIXED = {
    "traffic.setting_index",
    "map.map_seed",
    "route.route_seed",
    "route.length_m",
    "route.checkpoint_spacing_m",
    "sim.max_section_time_s",
    "history_length",
}
_NUMERIC = [(n, info, ann) for n, info, ann in _numeric_fields(EnvConfig) if n not in _FIXED]


def _value(info, ann) -> st.SearchStrategy:
    lo, hi, lo_open, hi_open = _bounds(info)
    if ann in (int, int | None):
        return st.integers(int(lo) + lo_open, int(hi) - hi_open)
    return st.floats(lo, hi, exclude_min=lo_open, exclude_max=hi_open, allow_nan=False)


def _range_pair(bottom: float, top: float) -> st.SearchStrategy:
    return st.tuples(st.floats(bottom, top), st.floats(bottom, top)).map(sorted)


@st.composite
def accepted_configs(draw) -> dict:
    from envs.config import TRAFFIC_RANGES

    data: dict = {
        "route": {"length_m": 400.0, "checkpoint_spacing_m": 200.0},
        "sim": {"max_section_time_s": 120.0},
    }
    chosen = draw(st.sets(st.sampled_from(range(len(_NUMERIC))), max_size=len(_NUMERIC)))
    for k in sorted(chosen):
        name, info, ann = _NUMERIC[k]
        *sections, leaf = name.split(".")
        node = data
        for s in sections:
            node = node.setdefault(s, {})
        node[leaf] = draw(_value(info, ann))
    for name in draw(st.sets(st.sampled_from(sorted(TRAFFIC_RANGES)))):
        data.setdefault("traffic", {})[name] = draw(_range_pair(*TRAFFIC_RANGES[name]))
    data.setdefault("vehicle", {})["roughness"] = draw(st.sampled_from(["none", "A", "C", "E"]))
    data.setdefault("wrist", {})["form"] = draw(st.sampled_from(["physical", "paper"]))
    data.setdefault("sleep", {})["model"] = draw(st.sampled_from(["paper", "vdv"]))
    return data


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=accepted_configs(), seed=st.integers(0, 1000), level=st.floats(0.0, 10.0))
def test_any_accepted_config_builds_an_env_and_drives_a_section(data, seed, level):
    try:
        cfg = make_env_config(data)
    except ConfigError:
        assume(False)  # refused at the boundary: fine, that is the other side of the contract
        return
    env = SleepCruiseEnv(cfg)
    obs, _ = env.reset(seed=seed)
    assert np.all(np.isfinite(obs))
    obs, r, _, _, info = env.step([level])
    assert np.all(np.isfinite(obs)), (obs, data)
    assert np.isfinite(r) and np.isfinite(info["peak_wrist_true_mps2"]), data


def test_reset_refuses_a_bool_trip_seed_and_mpc_option_given_twice() -> None:
    from envs.gym.env import SleepCruiseEnv

    env = SleepCruiseEnv(config={"route": {"length_m": 600.0}})
    with pytest.raises(ValueError, match=r"seed \(the trip seed\) = True: .*a bool is not a seed"):
        env.reset(seed=True)
    with pytest.raises(ValueError, match="'horizon_s' given twice"):
        make_controller("mpc-osqp:horizon=5,horizon_s=6")
