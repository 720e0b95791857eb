"""``sleepcruise bench ...``: the benchmarks of :mod:`toolkit.bench`, each printing its figures
(or one JSON object)."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from toolkit.cli.errors import fail
from toolkit.cli.options import DEFAULT_MAP, MapOnlyOpt, int_list, map_line, map_overrides

bench_app = typer.Typer(
    help="Benchmarks; each prints its figures (or one JSON object).", no_args_is_help=True
)


@bench_app.command("sim")
def bench_sim_cmd(
    trips: Annotated[int, typer.Option(help="full default trips to drive", min=1)] = 6,
    seed: Annotated[int, typer.Option(help="seed of trips and levels", min=0)] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    backend: Annotated[
        str, typer.Option(help="sim.backend: numba (built-in) or sumo (extra [sumo])")
    ] = "numba",
    setting: Annotated[int | None, typer.Option(
        help="traffic setting of the trips (its road class, traffic, …); default: the "
        "default config's (a smooth road)", min=0)] = None,
    map_kind: MapOnlyOpt = DEFAULT_MAP,
) -> None:
    """Simulation speed: simulated seconds per wall second, env step and reset times, on
    default trips of --map (the --json object names it: map)."""
    from envs.config import make_env_config
    from toolkit.bench.sim import bench_sim

    if backend not in ("numba", "sumo"):
        fail(f"--backend = {backend!r}: allowed numba, sumo")
    env = make_env_config(map_overrides(map_kind))
    res = bench_sim(n_trips=trips, seed=seed, progress=not json_out, backend=backend,
                    setting=setting, env_config=env)
    if json_out:
        typer.echo(json.dumps(res))
        return
    typer.echo(map_line(env))
    typer.echo(
        f"simulated seconds per wall second: {res['sim_seconds_per_wall_second']:,.0f} "
        f"({res['backend']}, {res['vehicles_mean']:.1f} vehicles around the ego)"
    )
    if "reference" in res:
        ref = res["reference"]
        typer.echo(
            f"  reference (built-in, same trips): {ref['sim_seconds_per_wall_second']:,.0f} "
            f"({ref['vehicles_mean']:.1f} vehicles)"
        )
    typer.echo(
        f"env step (one section):            median {res['env_step_ms_median']:.2f} ms, "
        f"p95 {res['env_step_ms_p95']:.2f} ms over {res['env_steps']} steps"
    )


@bench_app.command("train")
def bench_train_cmd(
    iterations: Annotated[int | None, typer.Option(
        help="iterations timed per policy (default 50; with --population 20 per population, "
        "the first min(3, N - 1) left out)", min=2)] = None,
    policies: Annotated[str, typer.Option(help="comma-separated policies")
                        ] = "lstm,transformer,mlp",
    population: Annotated[str | None, typer.Option(
        help="population sizes K, comma-separated (e.g. 4 or 1,2,4,8,16; each 1..64): time "
        "the population trainer (K members in one process) instead, reporting the paper "
        "schedule's CPU seconds per member against the env floor measured in the same run")
    ] = None,
    map_kind: MapOnlyOpt = DEFAULT_MAP,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """PPO training speed per policy, extrapolated to the paper's 2000 × 20 schedule, on
    trips of --map (--population: the members' env is on --map too). The map is printed
    (stderr with --population, so that its table ends with the schedule line) and the --json
    object names it (map)."""
    from envs.config import make_env_config

    names = tuple(p for p in policies.split(",") if p)
    env = make_env_config(map_overrides(map_kind))
    if population is not None:
        from toolkit.bench.train import bench_population, parse_populations, population_table

        try:
            sizes = parse_populations(population, "--population")
        except ValueError as err:
            fail(str(err))
        n = 20 if iterations is None else iterations
        res = bench_population(policies=names, populations=sizes, iterations=n,
                               warmup=min(3, n - 1), env_config=env)
        if json_out:
            typer.echo(json.dumps(res))
            return
        for line in population_table(res):
            typer.echo(line)
        typer.echo(f"{map_line(env)}: the members' env",
                   err=True)  # stderr: the table ends with its schedule line
        return
    from toolkit.bench.train import bench_train

    res = bench_train(policies=names, iterations=50 if iterations is None else iterations,
                      env_config=env)
    if json_out:
        typer.echo(json.dumps({**res, "map": map_overrides(map_kind)["map"]}))
        return
    typer.echo(map_line(env))
    for name, r in res.get("policies", res).items():
        if isinstance(r, dict) and "iterations_per_second" in r:
            typer.echo(f"{name:<12} {r['iterations_per_second']:6.2f} it/s   paper schedule "
                       f"{r['seconds_for_paper_schedule']:7.0f} s")


@bench_app.command("stacking")
def bench_stacking_cmd(
    members: Annotated[int, typer.Option(help="members M of the population", min=1, max=64)
                       ] = 4,
    policies: Annotated[str, typer.Option(help="comma-separated policies")
                        ] = "lstm,transformer,mlp",
    repeats: Annotated[int, typer.Option(help="passes timed per way", min=1)] = 20,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """One PPO minibatch pass (forward + backward, 20 samples per member) of M members: the
    population trainer's stacked layers against torch.func.vmap and M single policies."""
    import warnings

    from controllers.ppo.config import POLICIES
    from toolkit.bench.stacking import bench_stacking

    names = tuple(p for p in policies.split(",") if p)
    bad = [p for p in names if p not in POLICIES]
    if bad or not names:
        fail(f"--policies = {policies!r}: allowed a comma-separated subset of "
             f"{', '.join(POLICIES)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # vmap's per-sample fallback for nn.LSTM warns
        res = bench_stacking(names, members, repeats)
    if json_out:
        typer.echo(json.dumps(res))
        return
    typer.echo(f"{'policy':<12} {'stacked':>9} {'vmap':>9} {'sequential':>11}  (ms per pass, "
               f"M = {members})")
    for name, r in res.items():
        typer.echo(f"{name:<12} {1e3 * r['stacked_s']:9.2f} {1e3 * r['vmap_s']:9.2f} "
                   f"{1e3 * r['sequential_s']:11.2f}")


@bench_app.command("oracle")
def bench_oracle_cmd(
    seeds: Annotated[str, typer.Option(help="trip seeds, e.g. 0-1")] = "0-1",
    setting: Annotated[int, typer.Option(help="traffic setting of the trips", min=0,
                                         max=9999)] = 0,
    beam: Annotated[int, typer.Option(help="nodes kept per section", min=1, max=4096)] = 8,
    levels: Annotated[int, typer.Option(
        help="candidate levels per section, evenly spaced over 0..10", min=2, max=101)] = 11,
    objective: Annotated[str, typer.Option(
        help="reward (the paper's return), late (the least late sequence that never wakes "
        "the infant) or whole_route (every wake-up costs --wake-penalty)")] = "reward",
    wake_penalty: Annotated[float, typer.Option(
        help="whole_route: the price of one wake-up, in reward units", min=0.0, max=100.0)
    ] = 1.5,
    refine: Annotated[int, typer.Option(
        help="local-search passes after the beam, each halving the level step", min=0, max=6)
    ] = 3,
    convergence: Annotated[bool, typer.Option(
        help="also search with the beam doubled and the level grid refined (x3 the time)")
    ] = True,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Clairvoyant bound: seconds per default trip (target <= 30 s) and its relative change
    when the beam doubles or the level grid is refined (converged: < 1 %)."""
    from toolkit.bench.oracle import bench_oracle

    if objective not in ("reward", "late", "whole_route"):
        fail(f"--objective = {objective!r}: allowed reward, late, whole_route")
    res = bench_oracle(seeds=tuple(int_list(seeds, "--seeds")), setting=setting, beam=beam,
                       levels=levels, objective=objective, refine=refine,
                       convergence=convergence, wake_penalty=wake_penalty)
    if json_out:
        typer.echo(json.dumps(res))
        return
    typer.echo(f"bound: {res['seconds_per_trip_median']:.1f} s per trip (median; max "
               f"{res['seconds_per_trip_max']:.1f} s; target <= 30 s)")
    for name in ("beam_x2", "levels_x2"):
        change = res.get(f"{name}_max_rel_change")
        if change is not None:
            typer.echo(f"{name}: bound changes by at most {100 * change:.2f} %")


@bench_app.command("mpc")
def bench_mpc_cmd(
    sections: Annotated[int, typer.Option(help="sections driven per trip", min=1)] = 3,
    seeds: Annotated[str, typer.Option(help="trip seeds, e.g. 0-1")] = "0-1",
    level: Annotated[float, typer.Option(help="MPC trade-off level 0..10")] = 5.0,
    solvers: Annotated[str, typer.Option(help="MPCs, comma-separated")] = "mpc-osqp,mpc-casadi",
    replay: Annotated[bool, typer.Option(
        "--replay/--no-replay",
        help="also replay contexts recorded on a default trip of --map through both MPCs: "
             "cold and warm solve times and the OSQP-vs-CasADi first-move check")
    ] = True,
    map_kind: MapOnlyOpt = DEFAULT_MAP,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """MPCs in closed loop on default trips of --map: sim-s per wall-s (autopilot as
    reference), decision and solve times (median, p95, max), fallbacks per 1000 decisions by
    category; --replay records its contexts on the same map. The --json object names the map
    (map; replay.config.map)."""
    from envs.config import make_env_config
    from toolkit.bench.mpc import bench_mpc_env

    if not 0.0 <= level <= 10.0:
        fail(f"--level = {level}: allowed 0..10")
    names = tuple(x.strip() for x in solvers.split(",") if x.strip())
    unknown = sorted(set(names) - {"mpc-osqp", "mpc-casadi"})
    if unknown or not names:
        fail(f"--solvers = {solvers!r}: allowed a comma-separated list of mpc-osqp, mpc-casadi")
    seed_list = tuple(int_list(seeds, "--seeds"))
    env = make_env_config(map_overrides(map_kind))
    res = bench_mpc_env(solvers=names, n_sections=sections, seeds=seed_list, level=level,
                        progress=not json_out, env_config=env)
    if replay:
        from toolkit.bench.mpc_replay import bench_mpc_replay

        res["replay"] = bench_mpc_replay(level=level, env_config=env)
    if json_out:
        typer.echo(json.dumps(res, default=float))
        return
    typer.echo(map_line(env))
    typer.echo(f"{'autopilot':<11} {res['autopilot']['sim_seconds_per_wall_second']:8.0f} "
               "sim-s/wall-s (reference)")
    for name in names:
        r = res[name]
        if "error" in r:
            typer.echo(f"{name:<11} failed: {r['error']}")
            continue
        d, sv = r["decision_ms"], r["solve_ms"]
        fb = ", ".join(f"{k} {v:.1f}" for k, v in r["fallbacks_per_1000_decisions"].items())
        typer.echo(f"{name:<11} {r['sim_seconds_per_wall_second']:8.1f} sim-s/wall-s; decision "
                   f"median {d['median']:.3f} ms, p95 {d['p95']:.3f} ms, max {d['max']:.1f} ms; "
                   f"solve median {sv['median']:.3f} ms, p95 {sv['p95']:.3f} ms over "
                   f"{r['solves']} solves; fallbacks per 1000 decisions: {fb}")
    if replay:
        fm = res["replay"]["first_move"]
        typer.echo(f"first move |OSQP − CasADi| on recorded trip problems: {fm}")
