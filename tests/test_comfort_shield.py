"""The comfort shield on the low-level seat (issue 24; envs/kernel/shield.py,
envs/sim/comfort_shield.py, controllers/shielded.py): on constructed sections it keeps a
start that wakes the infant below the wake threshold, leaves gentle driving untouched, lets
stop lines and a braking leader win over comfort, decides from the Kalman estimate and never
from the true wrist, and is off bit for bit by default; its prediction rows are the physics'
step response and bad options are refused with one clear message.

Constructed sections: a 600 m straight, level road with two 300 m sections and no traffic
(the ``straight`` fixture); the red light and the stop sign of tests/test_stop_line.py; a
leader placed ahead of the ego that brakes (tests/test_kernel_schema.py's ``_place``).
"""

from __future__ import annotations

from itertools import product

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from test_kernel_schema import _place
from test_stop_line import LINE_M, RED_UNTIL_S, _red_from_start
from test_stop_line import _backend as _junction_backend

import sleepcruise as sc
from controllers.registry import make
from envs import kernel as K
from envs.config import ConfigError, EnvConfig, ShieldConfig, make_env_config
from envs.infant.wrist import wrist_state_space
from envs.maps.mapfile import save_route
from envs.maps.route import Route, Segment
from envs.sim.comfort_shield import (
    lag_wrist_system,
    prediction_rows,
    shield_arrays,
    shield_wrist_models,
)
from envs.sim.numba_backend import NumbaBackend

THRESHOLD_MPS2 = 2.0  # the wake threshold (EnvConfig().sleep.threshold_mps2)
TINY = ":margin=0.05"  # comfort bound 0.1 m/s²: infeasible almost everywhere


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> str:
    """A 600 m straight, level one-lane road at 20 m/s, checkpoints every 300 m."""
    route = Route(
        segments=(Segment(0.0, 600.0, 0.0, 20.0, 1),),
        junctions=(),
        checkpoints_m=np.array([0.0, 300.0, 600.0]),
        polyline_xy_m=np.zeros((2, 2)),
    )
    path = tmp_path_factory.mktemp("shield") / "straight.json"
    save_route(route, path)
    return str(path)


def _config(route_path: str, **extra) -> dict:
    """The straight road, no traffic, per-tick arrays, the trip goes on after a wake-up."""
    return {
        "route": {"path": route_path},
        "traffic": {"density_veh_per_km": 0.0},
        "sleep": {"on_wake": "continue"},
        "record_ticks": True,
        **extra,
    }


def _episode(spec: str, config: dict, seed: int = 0):
    return sc.run_episode(make(spec), sc.make(config=config), seed=seed)


def _counters(sections) -> tuple[int, int, int]:
    cols = ["shield_decisions", "shield_interventions", "shield_infeasible"]
    return tuple(int(x) for x in sections[cols].sum())


def _assert_same_trip(a, b) -> None:
    """Two trip records identical bit for bit: every tick array, every section column but
    the wall-clock decision time."""
    assert list(a.ticks) == list(b.ticks)
    for name in a.ticks:
        np.testing.assert_array_equal(a.ticks[name], b.ticks[name], err_msg=name)
    cols = [c for c in a.sections.columns if c != "decision_time_s"]
    assert a.sections[cols].equals(b.sections[cols])


# -- 1. a waking start, shielded -----------------------------------------------------------------
def test_level8_start_wakes_unshielded_and_not_shielded(straight):
    """A standstill start at level 8 on the empty straight: the autopilot's launch takes the
    true wrist over the wake threshold in the first section; behind the shield (bound
    0.8 × 2 = 1.6 m/s²) the same trip stays below it, because the shield cut the launch."""
    cfg = _config(straight)
    bare = _episode("actn:8", cfg).record
    shielded = _episode("shield(actn:8)", cfg).record
    first = bare.ticks["section"] == 0
    assert bare.ticks["wrist_true_mps2"][first].max() > THRESHOLD_MPS2  # measured 2.154
    assert bool(bare.sections["woke"].iloc[0])
    assert _counters(bare.sections) == (0, 0, 0)  # no shield, no counts

    assert len(shielded.sections) == len(bare.sections) == 2  # the same trip, both driven
    peak = shielded.ticks["wrist_true_mps2"].max()
    assert peak < THRESHOLD_MPS2  # measured 1.605: the bound plus the estimate's error
    assert peak < 0.8 * THRESHOLD_MPS2 + 0.05
    assert not shielded.sections["woke"].any()
    decisions, interventions, infeasible = _counters(shielded.sections)
    assert decisions > interventions > 0  # measured 394 decisions, 125 changed
    assert infeasible == 0  # from rest the comfort set is never empty
    assert int(shielded.sections["shield_interventions"].iloc[0]) > 0
    # it kept the wrist down by launching more gently, not by some other way round
    assert shielded.ticks["command_mps2"].max() < bare.ticks["command_mps2"].max()


# -- 2. gentle driving untouched -----------------------------------------------------------------
@pytest.mark.parametrize("level", [0, 1])
def test_shield_leaves_commands_unchanged_far_from_the_bound(straight, level):
    """Levels 0 and 1 on the straight never bring the wrist near the bound (true peaks 0.51
    and 0.72 m/s² against 1.6): the shield decides all along and changes nothing, so the
    trip is bit for bit the unshielded one."""
    cfg = _config(straight)
    bare = _episode(f"actn:{level}", cfg).record
    shielded = _episode(f"shield(actn:{level})", cfg).record
    assert bare.ticks["wrist_true_mps2"].max() < 0.5 * 0.8 * THRESHOLD_MPS2 + 0.05
    for name in ("command_mps2", "speed_mps", "wrist_true_mps2", *bare.ticks):
        np.testing.assert_array_equal(bare.ticks[name], shielded.ticks[name], err_msg=name)
    cols = [c for c in bare.sections.columns
            if c != "decision_time_s" and not c.startswith("shield_")]
    assert bare.sections[cols].equals(shielded.sections[cols])
    assert (shielded.sections["shield_decisions"] > 0).all()
    assert (shielded.sections["shield_interventions"] == 0).all()
    assert (shielded.sections["shield_infeasible"] == 0).all()


# -- 3. hard constraints win ---------------------------------------------------------------------
def _shielded_junction(tmp_path, kind: str, spec: str) -> NumbaBackend:
    b = _junction_backend(tmp_path, kind)  # tests/test_stop_line.py's junction, reset
    b.set_shield(make(spec).shield())
    b.reset(0)  # the shield takes effect at the reset
    assert b.kernel_globals["shield_on"] == 1.0
    return b


@pytest.mark.parametrize("options", ["", TINY])
def test_red_light_is_held_with_the_shield_on(tmp_path, options):
    """A red light 300 m ahead, red for the first 90 s (test_stop_line): with the shield on,
    the car stops at or before the line while it is red, stands still until green, then
    drives on; at margin 0.05 the shield caps the launch so low that it arrives after green,
    never past the line while red."""
    b = _shielded_junction(tmp_path, "signal", "shield(actn:8)" + options)
    _red_from_start(b)
    res = b.drive_section(8.0)
    t, s, v = res.ticks["time_s"], res.ticks["position_m"], res.ticks["speed_mps"]
    red = t < RED_UNTIL_S
    assert s[red].max() <= LINE_M - K.STOP_MARGIN_M + 0.05  # measured 299.20 / 299.29
    if options == TINY:
        # the comfort bound (0.1 m/s²) caps the launch so low that the car reaches the line
        # only after green: it never passed it while red (above) and did not have to stop
        assert s[red].max() < LINE_M - 5.0
    else:
        i_stop = int(np.argmax(v == 0.0))
        assert v[i_stop] == 0.0 and t[i_stop] < RED_UNTIL_S - 5.0
        held = (t >= t[i_stop]) & red
        assert np.all(v[held] == 0.0) and np.ptp(s[held]) == 0.0
    assert s[-1] > LINE_M + 100.0  # it went on at green
    assert res.collisions == 0
    assert res.shield_decisions > 0 and res.shield_interventions > 0
    if options == TINY:  # every command capped to the crawl the 0.1 m/s² bound allows
        assert res.shield_interventions == res.shield_decisions


def test_stop_sign_is_served_with_a_tiny_margin(tmp_path):
    """A stop sign at 300 m (4 s dwell), margin 0.05: the car stops short of the line, waits
    the dwell within the stop zone and only then crosses (test_stop_line's check)."""
    b = _shielded_junction(tmp_path, "stop", "shield(actn:8)" + TINY)
    b._trip.dwell_s[0] = 4.0
    res = b.drive_section(8.0)
    s, v = res.ticks["position_m"], res.ticks["speed_mps"]
    i_cross = int(np.searchsorted(s, LINE_M, side="right"))
    assert i_cross < len(s), "never crossed"
    before = slice(0, i_cross)
    waiting = (LINE_M - s[before] < K.STOP_ZONE_M + 1.0) & (v[before] < 0.3)
    assert waiting.sum() * b.config.sim.dt_s >= 4.0 - 1e-9
    # it came to rest short of the stopping point, STOP_MARGIN_M before the line (the
    # departure after the dwell creeps on below 0.3 m/s: the shield's 0.1 m/s² launch)
    at_rest = v[before] == 0.0
    assert at_rest.any()
    assert s[before][at_rest].max() <= LINE_M - K.STOP_MARGIN_M + 0.05  # measured 299.24
    assert res.shield_infeasible > 0


@pytest.fixture(scope="module")
def lead_road(tmp_path_factory) -> str:
    route = Route(
        segments=(Segment(0.0, 400.0, 0.0, 15.0, 1),),
        junctions=(),
        checkpoints_m=np.array([0.0, 400.0]),
        polyline_xy_m=np.zeros((2, 2)),
    )
    path = tmp_path_factory.mktemp("lead") / "lead.json"
    save_route(route, path)
    return str(path)


@pytest.mark.parametrize(
    ("speed_factor", "name"),
    [(0.2, "slows to 3 m/s"), (0.001, "brakes to a standstill")],
)
def test_braking_leader_is_not_hit_with_a_tiny_margin(lead_road, speed_factor, name):
    """The ego at 15 m/s, a leader 40 m ahead at 15 m/s whose desired speed drops to
    ``speed_factor`` × 15 m/s: it brakes at the world's hardest (8 m/s²) and slows to 3 m/s,
    or stops and stays (the section then ends at its time wall). With margin 0.05 the
    comfort bound is infeasible while braking, yet there is no collision, the gap stays
    positive and near the standstill gap, and the AEB behind the shield is seldom needed."""
    cfg = make_env_config(
        route={"path": lead_road},
        traffic={"density_veh_per_km": 0.0, "max_vehicles": 4},
        imu={"noise_std_mps2": 0.0, "car_noise_std_mps2": 0.0, "bias_std_mps2": 0.0},
    )
    b = NumbaBackend(cfg)
    b.set_shield(make("shield(actn:8)" + TINY).shield())
    b.reset(0)
    b.state.ego[K.E_V] = 15.0
    _place(b, 1, 40.0 + cfg.vehicle.length_m, 0.0, 15.0)
    b.state.veh[1, K.V_V0F] = speed_factor
    res = b.drive_section(8.0)
    gap = res.ticks["lead_gap_m"]
    seen = np.isfinite(gap)
    assert seen.mean() > 0.5  # the leader is ahead most of the section: not vacuous
    lead_v = b.state.veh[1, K.V_V]
    assert lead_v < 3.1, name  # the leader did slow down
    assert res.collisions == 0 and res.traffic_collisions == 0
    assert gap[seen].min() > 0.0
    # the shield's hard bound keeps the gap, the AEB is a last resort: within 15 % of the
    # standstill gap (2.8 m at level 8; measured 2.85 / 2.74 m, the bare autopilot's
    # 5.92 / 2.47 m) with 10 / 7 AEB events. With the hard bound dropped (a mutant that
    # returns INF) the AEB fired 1688 / 20510 times and the gap fell to 2.18 / 1.20 m.
    assert gap[seen].min() >= 0.85 * b.params_at(8.0).as_array()[K.P_GAP]
    assert res.aeb_events <= 20
    assert res.shield_infeasible > 0  # measured 81 / 130


# -- 4. the estimate, never the true wrist -------------------------------------------------------
@pytest.mark.parametrize("robust", [False, True])
def test_shield_decides_from_the_estimate_not_the_true_wrist(straight, robust):
    """Four branches of one trip from the same snapshot (a standstill start, level 6), the
    longitudinal wrist state pushed by δ = (4 mm, 2 cm/s) or not, in the true wrist
    ``w_x`` (W) and/or in the Kalman estimate ``kf_x`` (K): base, W, K, WK.

    In a tick the kernel computes the command (the shield's decision) before the wrist and
    the filter move, and the shield then holds its decision for ``period_s`` (10 ticks)
    unless the seated command changes. So the first decision is a function of what the
    shield reads at the snapshot. It is limiting there (the level-6 launch is cut), so it
    responds to its input: δ in the estimate changes it (K ≠ base), and a shield that read
    the true wrist would change it in W. It must not: W's first decision equals base's and
    WK's equals K's, although W's true wrist differs from the first tick on. Later the
    truth reaches the shield only the fair way, through the wearable and the filter: W's
    commands do differ from base's once the filter has seen the pushed wrist.
    The robust variant's corner models start from their own states (driven by the car's
    acceleration, never the wrist): the same holds for it."""
    spec = "shield(actn:6)" + (":robust=true" if robust else "")
    env = sc.make(config=_config(straight))
    base = env.unwrapped
    base.set_shield(make(spec).shield())
    env.reset(seed=0)
    snap = base.snapshot()
    delta = np.array([0.004, 0.02])
    ticks = {}
    for branch in ("base", "W", "K", "WK"):
        base.restore(snap)
        st = base.backend.state
        if "W" in branch:
            st.w_x[0] += delta
        if "K" in branch:
            st.kf_x[0, :2] += delta
        env.step([6.0])
        ticks[branch] = base.backend.last_result.ticks
    hold = int(round(ShieldConfig().period_s / base.config.sim.dt_s))
    u = {k: v["command_mps2"] for k, v in ticks.items()}
    free = _episode("actn:6", _config(straight)).record.ticks["command_mps2"][0]
    assert u["base"][0] < free - 0.1  # the shield is limiting: 1.56 (1.48 robust) < 1.7
    assert abs(u["K"][0] - u["base"][0]) > 0.03  # it responds to the estimate
    # the true wrist was pushed, the first decision did not move
    w_true = {k: v["wrist_true_mps2"] for k, v in ticks.items()}
    assert abs(w_true["W"][0] - w_true["base"][0]) > 0.3
    np.testing.assert_array_equal(u["W"][:hold], u["base"][:hold])
    np.testing.assert_array_equal(u["WK"][:hold], u["K"][:hold])
    # ... and reached later decisions through the sensor and the filter only
    n = min(len(u["W"]), len(u["base"]))
    assert not np.array_equal(u["W"][:n], u["base"][:n])


# -- 5. off = today's trips ----------------------------------------------------------------------
def test_shield_off_is_bit_for_bit_the_unshielded_trip():
    """A generated map with traffic: the default config (shield off), an env whose shield was
    switched on for a trip and back off with ``set_shield(None)``, and a config with the
    shield off but every other shield option changed drive the same trip bit for bit, and
    count no shield decision. (tests/ holds no golden-trip test; five trips, levels 2, 3, 5
    and 8 and mpc-osqp, one with the wrist faults, were checked once against the tree before
    the shield, 1956c25^: every tick array and the section table hashed, all identical.)"""
    cfg = {"route": {"length_m": 1500.0}, "record_ticks": True}
    ref = _episode("actn:5", cfg, seed=3).record
    assert _counters(ref.sections) == (0, 0, 0)

    env = sc.make(config=cfg)
    shielded = sc.run_episode(make("shield(actn:5)"), env, seed=3).record
    assert _counters(shielded.sections)[1] > 0  # the shield did drive that trip
    env.unwrapped.set_shield(None)
    again = sc.run_episode(make("actn:5"), env, seed=3).record
    _assert_same_trip(ref, again)

    off = {"enabled": False, "margin": 0.3, "robust": True, "horizon_s": 3.0,
           "preempt_stops": False, "period_s": 0.5}
    other = _episode("actn:5", {**cfg, "shield": off}, seed=3).record
    _assert_same_trip(ref, other)


# -- 6. the robust variant's models --------------------------------------------------------------
def test_robust_shield_predicts_over_nine_wrist_models():
    """``robust``: the nominal wrist and the 8 corners of m, k, c × exp(±spread); each has its
    own prediction rows (the nominal's first) and its own per-tick wrist step. (Whether it
    wakes fewer infants than the nominal shield on mismatched wrists is not asserted: on
    3 km trips with ``wrist_param_spread`` 0.3 it woke 19 of 20 against the nominal's 9.)"""
    nominal = EnvConfig()
    assert shield_arrays(nominal).rows.shape[0] == 1
    env = sc.make(config={"route": {"length_m": 900.0}, "faults": {"wrist_param_spread": 0.3}})
    backend = env.unwrapped.backend
    spec_cfg = make("shield(actn:8):robust=true").shield()
    env.unwrapped.set_shield(spec_cfg)
    arrays = backend.shield_prediction
    assert arrays.rows.shape[0] == 9 and arrays.bank_a.shape[0] == 9
    cfg = nominal.model_copy(update={"shield": spec_cfg})
    models = shield_wrist_models(cfg)
    w0 = nominal.wrist
    ratios = sorted(
        (m.mass_kg / w0.mass_kg, m.stiffness_npm / w0.stiffness_npm,
         m.damping_nspm / w0.damping_nspm)
        for m in models[1:]
    )
    f = np.exp(spec_cfg.robust_spread)
    expected = sorted(product((1.0 / f, f), repeat=3))
    np.testing.assert_allclose(ratios, expected, rtol=1e-12)
    assert models[0] == w0
    np.testing.assert_array_equal(arrays.rows[0], shield_arrays(
        nominal.model_copy(update={"shield": ShieldConfig(enabled=True)})).rows[0])
    assert all(not np.array_equal(arrays.rows[0], arrays.rows[j]) for j in range(1, 9))
    env.reset(seed=0)
    assert backend.state.shield_x.shape == (9, 2)


# -- 7. bad input --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "option", "fragments"),
    [
        ("shield(actn:8):margin=2", "margin", ("shield.margin = 2.0", "allowed (0, 1]")),
        ("shield(actn:8):foo=1", "foo", ("option 'foo' is unknown",
                                         "allowed options: margin, horizon_s, ", "robust_spread")),
        ("shield(actn:8):robust=maybe", "robust", ("robust = 'maybe'", "allowed true or false")),
        ("shield(actn:8):margin=abc", "margin", ("margin = 'abc'", "allowed a number")),
    ],
)
def test_bad_shield_spec_is_refused_with_one_clear_message(spec, option, fragments):
    with pytest.raises(ValueError) as err:
        make(spec)
    text = str(err.value)
    for fragment in fragments:
        assert fragment in text, text
    # one message: one line names the option (and it is not buried in a traceback's text)
    assert sum(f"{option} =" in line or f"'{option}'" in line
               for line in text.splitlines()) == 1, text
    assert "validation error" not in text and "errors.pydantic.dev" not in text


def test_bad_shield_config_is_refused_naming_the_option_and_the_allowed_values():
    # check_step_s = 2 is out of its own range before it is compared with the horizon
    with pytest.raises(ValueError) as err:
        ShieldConfig(check_step_s=2, horizon_s=1)
    text = str(err.value)
    assert "1 validation error" in text and "check_step_s" in text
    assert "less than or equal to 0.5" in text, text
    with pytest.raises(ConfigError) as err:
        make_env_config(shield={"check_step_s": 2, "horizon_s": 1})
    assert "shield.check_step_s = 2: Input should be less than or equal to 0.5; allowed " \
           "(0, 0.5]" in str(err.value)
    # a step in range but longer than the horizon: the cross-field message
    with pytest.raises(ValueError, match=r"shield\.check_step_s = 0\.4: above shield\.horizon_s"
                                         r" = 0\.3; allowed a step at most the horizon"):
        ShieldConfig(check_step_s=0.4, horizon_s=0.3)
    with pytest.raises(ValueError, match=r"500 prediction samples: allowed at most 200"):
        ShieldConfig(horizon_s=5.0, check_step_s=0.01)


# -- 8. the prediction rows are the physics ------------------------------------------------------
def test_prediction_rows_are_the_lag_and_wrist_step_response():
    """``prediction_rows`` at t = k·step, from rest under a held unit command: python-
    control's step response of the lag + wrist system to 1e-9; its free-response columns
    (a, x_w, ẋ_w) its initial responses; the same from the world's own parts (the wrist's
    state space behind a first-order lag) and from an ODE solver; the held command's wrist
    acceleration settles at 1 (physical form: the wrist moves with the car), 2 in the
    paper's form (it counts the car's acceleration twice)."""
    cfg = EnvConfig()
    wrist, tau = cfg.wrist, cfg.vehicle.actuator_lag_s
    assert wrist.form == "physical"
    step, n = 0.05, 60
    rows = prediction_rows(wrist, tau, step, n)
    assert rows.shape == (n, 4)
    t = step * np.arange(n + 1)
    system = lag_wrist_system(wrist, tau)
    forced = control.forced_response(system, t, np.ones_like(t))
    np.testing.assert_allclose(rows[:, 3], np.ravel(forced.outputs)[1:], rtol=0, atol=1e-9)
    for i in range(3):
        x0 = np.eye(3)[i]
        free = control.initial_response(system, t, x0)
        np.testing.assert_allclose(rows[:, i], np.ravel(free.outputs)[1:], rtol=0, atol=1e-9)
    # the world's parts: a first-order lag into the infant's wrist (envs.infant.wrist)
    world = control.series(control.tf([1.0], [tau, 1.0]), wrist_state_space(wrist))
    world_step = control.step_response(world, t)
    np.testing.assert_allclose(rows[:, 3], np.ravel(world_step.outputs)[1:], rtol=0, atol=1e-9)
    # an ODE solver on the equations of the module docstring
    m, k, c = wrist.mass_kg, wrist.stiffness_npm, wrist.damping_nspm

    def rhs(_t, z):
        a, x, xd = z
        return [(1.0 - a) / tau, xd, -(k / m) * x - (c / m) * xd - a]

    sol = solve_ivp(rhs, (0.0, t[-1]), [0.0, 0.0, 0.0], t_eval=t[1:], rtol=1e-11, atol=1e-13,
                    method="DOP853")
    alpha = -(k / m) * sol.y[1] - (c / m) * sol.y[2]
    np.testing.assert_allclose(rows[:, 3], alpha, rtol=0, atol=1e-8)
    # the lagged step overshoots (the wrist rings: peak > 1) and settles at 1
    assert rows[:, 3].max() > 1.0
    settled = prediction_rows(wrist, tau, 0.5, 100)
    assert settled[-1, 3] == pytest.approx(1.0, abs=1e-9)
    assert control.dcgain(system) == pytest.approx(1.0, abs=1e-12)
    paper = wrist.model_copy(update={"form": "paper"})
    assert prediction_rows(paper, tau, 0.5, 100)[-1, 3] == pytest.approx(2.0, abs=1e-9)
