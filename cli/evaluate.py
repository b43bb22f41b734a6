"""``charsim eval ...``: measure the policy against its bar."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from charsim.cli.common import console, default_out_dir, errors_to_exit, on_interrupt
from charsim.io import not_there

app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, add_completion=False,
                  help="Evaluate models against their measured bars.")


@app.command("policy")
@errors_to_exit
def policy(
    model: Path | None = typer.Option(None, "--model", help="policy.zip [default: the shipped policy]."),
    config: str | None = typer.Option(None, "--config", "-c", help="Scenario YAML or shipped name [default: the policy's training scenario]."),
    density: float | None = typer.Option(None, "--density", help="Arrivals per entry [veh/h per entry] [default: 400]."),
    seeds: str = typer.Option("1001,1002,1003,1004,1005,1006,1007,1008", "--seeds", help="Comma list of simulation seeds (not used in training)."),
    controlled_share: float = typer.Option(0.5, "--controlled-share", help="Share of inserted vehicles driven by the policy [0..1]."),
    steps: int = typer.Option(3000, "--steps", help="Simulation steps per seed [steps]."),
    min_steps: int = typer.Option(200, "--min-steps", help="Shortest trajectory in the correlations [steps], >= 0 and < --steps."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Write the report as JSON here."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
) -> None:
    """Spearman rho of character vs behaviour, universality (c vs random c'), success rate.

    Prints the measured bar of the universal-policy issue and whether it is met.
    """
    from charsim.config import override, resolve_scenario
    from charsim.io import check_out_file, write_json
    from charsim.policy.controller import PolicyController
    from charsim.evaluation.metrics import json_safe
    from charsim.evaluation.policy import evaluate_policy
    from charsim.policy.train import training_scenario_of

    if out is not None:
        check_out_file(out, overwrite=overwrite)  # a bad --out fails now, not after the simulations
    _check_steps(steps, min_steps)
    cfg = resolve_scenario(config) if config else training_scenario_of(model)
    cfg = override(cfg, **{"demand.density": density if density is not None else 400.0,
                           "demand.controlled_share": controlled_share,
                           "sim.steps": steps, "control.controller": "policy",
                           "control.model": str(model) if model else None})
    seed_list = _seed_list(seeds)
    ctrl = PolicyController(model)
    progress = Progress(TextColumn("[bold]{task.fields[stage]}[/]"), BarColumn(),
                        TextColumn("{task.completed}/{task.total} simulations"), TimeElapsedColumn(),
                        TimeRemainingColumn(), console=console)
    with progress:
        task = progress.add_task("eval", total=3 * len(seed_list), stage="eval")
        rep = evaluate_policy(cfg, ctrl, seed_list, min_steps=min_steps,
                              progress=lambda st, k, n: progress.update(task, completed=k, stage=st))
    rep["model"] = str(model) if model is not None else "(shipped)"
    t = Table(title=f"universal policy — density {rep['density']:g} veh/h per entry")
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_column("bar")
    b = rep["bar"]
    t.add_row("trajectories (>= min steps)", str(rep["trajectories"]), _ok(b["trajectories>=200"]) + " >= 200")
    t.add_row("rho(c1, mean speed)", f"{rep['rho_c1_speed']:.3f}", _ok(b["rho_c1_speed>=0.5"]) + " >= 0.5")
    t.add_row("rho(c2, mean time gap)", f"{rep['rho_c2_time_gap']:.3f}", _ok(b["rho_c2_time_gap>=0.3"]) + " >= 0.3")
    if "rho_c2_time_gap_all" in rep:
        t.add_row("  same, stopped steps too", f"{rep['rho_c2_time_gap_all']:.3f}", "(reported only)")
    t.add_row("rho(c3, accel std)", f"{rep['rho_c3_accel_std']:.3f}", _ok(b["rho_c3_accel_std<=-0.3"]) + " <= -0.3")
    lo, hi = rep["universality_ci95"]
    t.add_row("return gain c vs c' (pairs)", f"{rep['universality_mean_gain']:.3f} [{lo:.3f}, {hi:.3f}] ({rep['universality_pairs']})",
              _ok(b["universal_ci_above_0"]) + " CI > 0")
    t.add_row("success (arrived, no crash)", f"{rep['success_rate_controlled']:.3f}", _ok(b["success>=0.95"]) + " >= 0.95")
    t.add_row("collision rate: policy / SUMO", f"{rep['collision_rate_controlled']:.3f} / {rep['collision_rate_background']:.3f}", "")
    console.print(t)
    console.print("bar met" if rep["bar_met"] else "bar NOT met")
    if out is not None:
        write_json(out, json_safe(rep))  # strict JSON: a measure that could not be taken is null
    else:
        console.print_json(json.dumps(json_safe(rep)))


@app.command("checkpoints")
@errors_to_exit
def checkpoints(
    run: Path = typer.Argument(..., help="Policy training run directory (with checkpoints/step_*.zip)."),
    seeds: str = typer.Option("2001,2002,2003,2004", "--seeds", help="Validation seeds: not used in training, and not the held-out seeds of the model card."),
    density: float = typer.Option(400.0, "--density", help="Arrivals per entry [veh/h per entry]."),
    controlled_share: float = typer.Option(0.5, "--controlled-share", help="Share of inserted vehicles driven by the policy [0..1]."),
    steps: int = typer.Option(3000, "--steps", help="Simulation steps per seed [steps]."),
    min_steps: int = typer.Option(200, "--min-steps", help="Shortest trajectory in the correlations [steps], >= 0 and < --steps."),
    workers: int = typer.Option(1, "--workers", "-w", help="Candidates evaluated in parallel (processes)."),
    min_transitions: int = typer.Option(0, "--min-transitions", help="Skip snapshots with fewer transitions [-]."),
    finalists: int | None = typer.Option(None, "--finalists", help="Run the universality test (2 sims per seed) only for this many best by behaviour [default: all]."),
) -> None:
    """Measure every checkpoint of a policy run on validation seeds; keep the best.

    Writes RUN/selection.json and RUN/policy_selected.zip (what `make models` ships).
    """
    from charsim.evaluation.checkpoints import candidates, select_checkpoint

    from charsim.io import check_out_file

    why = not_there(run, "directory")
    if why:
        raise ValueError(f"run directory '{run}' {why} (give the --out directory of "
                         "'charsim train policy')")
    check_out_file(run / "selection.json", overwrite=True)  # RUN must take the results
    seed_list = _seed_list(seeds)
    _check_steps(steps, min_steps)
    if density <= 0:
        raise ValueError(f"--density {density}; need > 0 veh/h per entry")
    if not 0.0 < controlled_share <= 1.0:
        raise ValueError(f"--controlled-share {controlled_share}; need a share in (0, 1]")
    if min_transitions < 0:
        raise ValueError(f"--min-transitions {min_transitions}; need >= 0")
    if finalists is not None and finalists < 1:
        raise ValueError(f"--finalists {finalists}; need >= 1")
    n_c = len([c for c in candidates(run) if c[0] >= min_transitions]) or 1
    n = n_c + (n_c if finalists is None else min(finalists, n_c))
    progress = Progress(TextColumn("[bold]checkpoints[/]"), BarColumn(), TextColumn("{task.completed}/{task.total} measurements"),
                        TimeElapsedColumn(), TimeRemainingColumn(), console=console)
    with progress:
        task = progress.add_task("sel", total=n)
        res = select_checkpoint(run, seed_list, density=density, controlled_share=controlled_share,
                                steps=steps, min_steps=min_steps, workers=workers,
                                min_transitions=min_transitions,
                                finalists=finalists,
                                progress=lambda k, tot: progress.update(task, completed=k))
    t = Table(title=f"checkpoints of {escape(str(run))} on validation seeds {res['seeds']}")
    for c in ("transitions", "rho c1 speed", "rho c2 gap", "rho c3 accel", "gain c vs c' [95% CI]", "success", "score"):
        t.add_column(c, justify="right")
    for r in res["candidates"]:
        mark = " *" if r["transitions"] == res["chosen"] else ""
        gain = "—"
        if r["universality_ci95"] is not None:
            lo, hi = r["universality_ci95"]
            gain = f"{r['universality_mean_gain']:.2f} [{lo:.2f}, {hi:.2f}]"
        t.add_row(f"{r['transitions']:,}{mark}", f"{r['rho_c1_speed']:.3f}", f"{r['rho_c2_time_gap']:.3f}",
                  f"{r['rho_c3_accel_std']:.3f}", gain,
                  f"{r['success_rate_controlled']:.3f}", f"{r['score']:+.3f}")
    console.print(t)
    console.print(f"chosen: {res['chosen']:,} transitions -> {escape(str(run / 'policy_selected.zip'))} "
                  f"({res['wall_time_s'] / 60:.1f} min)")


def _check_steps(steps: int, min_steps: int) -> None:
    """--steps and --min-steps of the policy evaluations: a trajectory must be able to count."""
    if steps < 1:
        raise ValueError(f"--steps {steps}; need an integer >= 1")
    if min_steps < 0:
        raise ValueError(f"--min-steps {min_steps}; need an integer >= 0")
    if steps <= min_steps:
        raise ValueError(f"--steps {steps} must exceed --min-steps {min_steps}: no trajectory of "
                         f">= {min_steps} steps fits in a {steps}-step simulation")


def _seed_list(seeds: str) -> list[int]:
    return _int_list(seeds, "--seeds", low=0)


def _each_once(vals: list, opt: str, text: str) -> list:
    """``vals`` if no value repeats (a repeated seed would count its simulation twice)."""
    twice = sorted({v for v in vals if vals.count(v) > 1})
    if twice:
        raise ValueError(f"{opt} {text!r} lists {', '.join(f'{v:g}' for v in twice)} more than "
                         "once; give each value once")
    return vals


INFORMATIVE_IIN_CHECKS = ("c1_best_r2",)  # reported beside the bar, not in it (bar_met)


def _ok(flag: bool) -> str:
    return "ok" if flag else "NO"


@app.command("iin")
@errors_to_exit
def iin(
    data: Path = typer.Option(..., "--data", "-d", help="Held-out dataset (.parquet), generated with a seed not used in training."),
    model: Path | None = typer.Option(None, "--model", "-m", help="IIN model directory or iin.pt [default: the shipped LSTM IIN]."),
    n: int = typer.Option(2000, "--n", help="Inferences (random windows) per cell [windows], >= 1."),
    lengths: str = typer.Option("10,100,200", "--lengths", help="Window lengths l [steps], comma list."),
    noises: str = typer.Option("0,0.05,0.1,0.2", "--noises", help="Test noise levels sigma_test [normalised units], comma list."),
    robust_length: int = typer.Option(100, "--robust-length", help="Window length of the robustness curve [steps], >= 1."),
    seed: int = typer.Option(0, "--seed", help="Seed of the windows and the test noise."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Write the report as JSON here."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
) -> None:
    """Accuracy of an IIN at several l and sigma_test, MSE vs the prior guess, R^2, c_sigma error.

    Prints the measured bar of the IIN issue and whether it is met.
    """
    from charsim.iin.data import read_pairs
    from charsim.iin.model import check_compatible, load_iin, shipped_iin_path
    from charsim.evaluation.iin import iin_report
    from charsim.evaluation.metrics import json_safe
    from charsim.io import check_out_file, write_json

    if out is not None:
        check_out_file(out, overwrite=overwrite)  # a bad --out fails now, not after the evaluation
    ls = _int_list(lengths, "--lengths", low=1)
    ns = _float_list(noises, "--noises")
    if seed < 0:
        raise ValueError(f"--seed {seed}; need an integer >= 0")
    if n < 1:
        raise ValueError(f"--n {n}; need >= 1 inferences")
    if robust_length < 1:
        raise ValueError(f"--robust-length {robust_length}; need an integer >= 1 [steps]")
    net = load_iin(model if model is not None else shipped_iin_path("lstm"))
    ts = read_pairs(data)
    check_compatible(net, ts.obs_dim, ts.act_dim, source=f"dataset '{data}'")
    longest = int(ts.lengths.max()) if len(ts) else 0
    for opt, v in (("--lengths", max(ls)), ("--robust-length", robust_length)):
        if v > longest:  # windows are full windows: found now, not after the other cells
            raise ValueError(f"{opt}: no trajectory of dataset '{data}' has >= {v} steps "
                             f"(the longest has {longest}); need window lengths <= {longest}")
    progress = Progress(TextColumn("[bold]eval iin[/]"), BarColumn(), TextColumn("{task.completed}/{task.total} cells"),
                        TimeElapsedColumn(), TimeRemainingColumn(), console=console)
    with progress:
        task = progress.add_task("iin", total=len(ls) + len(ns))
        rep = iin_report(net, ts, n=n, lengths=tuple(ls), noises=tuple(ns), robust_length=robust_length,
                         seed=seed, progress=lambda k, tot: progress.update(task, completed=k))
    t = Table(title=f"IIN ({rep['arch']}) on {rep['trajectories']} held-out trajectories, sigma_test = 0")
    for c in ("l", "accuracy (mean ± 3 std)", "prior guess", "MSE / prior", "R² c1, c2, c3", "ĉ_sigma MAE (prior)"):
        t.add_column(c, justify="right")
    for r in rep["by_length"]:
        t.add_row(str(r["l"]), f"{r['accuracy_mean']:.4f} ± {3 * r['accuracy_std']:.4f}",
                  f"{r['prior_accuracy_mean']:.4f}", f"{r['mse_ratio']:.3f}",
                  ", ".join(f"{v:.2f}" for v in r["r2"]),
                  f"{r['sigma_mae']:.3f} ({r['sigma_mae_prior']:.3f})")
    console.print(t)
    t2 = Table(title=f"robustness: accuracy at l = {rep['robustness_length']} over sigma_test")
    t2.add_column("sigma_test", justify="right")
    t2.add_column("accuracy (mean ± 3 std)", justify="right")
    for r in rep["robustness"]:
        t2.add_row(f"{r['noise']:g}", f"{r['accuracy_mean']:.4f} ± {3 * r['accuracy_std']:.4f}")
    console.print(t2)
    for k, v in rep["bar"].items():
        aside = "  (informative, not part of the bar)" if k in INFORMATIVE_IIN_CHECKS else ""
        console.print(f"  {_ok(v)}  {k}{aside}")
    console.print("bar met" if rep["bar_met"] else "bar NOT met")
    if out is not None:
        write_json(out, json_safe(rep))  # strict JSON: a measure that could not be taken is null



@app.command("drivers")
@errors_to_exit
def drivers(
    out: Path | None = typer.Option(None, "--out", "-o", help="Report directory (new or empty) [default: runs/drivers-<timestamp>]."),
    vehicles: int = typer.Option(50, "--vehicles", "-n", help="Vehicles per driver type [veh], >= 1."),
    seed: int = typer.Option(1, "--seed", help="Root seed of every run (same arrivals and routes for every type), >= 0."),
    workers: int = typer.Option(1, "--workers", "-j", help="Driver types simulated in parallel [processes], >= 1."),
    types: str | None = typer.Option(None, "--types", help="Comma list of driver types or models (krauss, idm, acc) [default: all]."),
    config: str | None = typer.Option(None, "--config", "-c", help="Base scenario YAML or shipped name [default: default]."),
    density: float | None = typer.Option(None, "--density", help="Arrivals per entry [veh/h per entry], > 0 [default: the scenario's]."),
    iin_: Path | None = typer.Option(None, "--iin", help="IIN model directory or iin.pt [default: the shipped LSTM IIN]."),
    min_steps: int = typer.Option(100, "--min-steps", help="Shortest observation of a counted vehicle [steps], >= 1."),
    max_steps: int = typer.Option(6000, "--max-steps", help="Longest run per driver type [steps], >= 1."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out (only once the new report is complete)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, only the result."),
) -> None:
    """What SUMO's own drivers read as: ĉ per driver type (Krauss, IDM, ACC), no policy.

    One run per driver type, every vehicle a SUMO driver of that type, inferred by the
    online IIN; writes OUT/REPORT.md, drivers.png, types.csv, vehicles.csv, summary.json.
    """
    import math

    from charsim.config import override, resolve_scenario
    from charsim.evaluation.drivers import driver_types, drivers_report
    from charsim.io import check_out_dir

    checks = {"--vehicles": (vehicles, "an integer >= 1", vehicles >= 1),
              "--seed": (seed, "an integer >= 0", seed >= 0),
              "--workers": (workers, "an integer >= 1", workers >= 1),
              "--min-steps": (min_steps, "an integer >= 1", min_steps >= 1),
              "--max-steps": (max_steps, "an integer >= 1", max_steps >= 1),
              "--density": (density, "a finite number > 0",
                            density is None or (math.isfinite(density) and density > 0))}
    for opt, (v, valid, ok) in checks.items():  # name the option, before any work starts
        if not ok:
            raise ValueError(f"{opt} {v}; need {valid}")
    if min_steps > max_steps:
        raise ValueError(f"--min-steps {min_steps} exceeds --max-steps {max_steps}: no vehicle "
                         f"could be observed {min_steps} steps in a {max_steps}-step run")
    cfg = resolve_scenario(config or "default")
    cfg = override(cfg, **{"sim.seed": seed, "demand.density": density,
                           "inference.model": str(iin_) if iin_ is not None else None})
    chosen = driver_types(types.split(",") if types is not None else None, cfg.vtypes)
    out_dir = out or default_out_dir("drivers-")
    check_out_dir(out_dir, overwrite)
    on_interrupt(f"workers and SUMO stopped; nothing was written to '{out_dir}'")
    progress = Progress(TextColumn("[bold]eval drivers[/]"), BarColumn(),
                        TextColumn("{task.completed}/{task.total} driver types"),
                        TextColumn("{task.fields[info]}", markup=False), TimeElapsedColumn(),
                        TimeRemainingColumn(), console=console, disable=quiet)
    command = " ".join(["charsim eval drivers", f"--out {out_dir}", f"--vehicles {vehicles}",
                        f"--seed {seed}", f"--workers {workers}"] + [f"{o} {v}" for o, v in (
        ("--types", types), ("--config", config), ("--density", density), ("--iin", iin_),
        ("--min-steps", min_steps if min_steps != 100 else None),
        ("--max-steps", max_steps if max_steps != 6000 else None)) if v is not None])
    with progress:
        task = progress.add_task("drivers", total=len(chosen), info="")
        summ = drivers_report(out_dir, cfg, chosen, vehicles=vehicles, min_steps=min_steps,
                              max_steps=max_steps, workers=workers, overwrite=overwrite,
                              command=command,
                              progress=lambda k, n, name: progress.update(task, completed=k, info=name))
    t = Table(title=f"what SUMO's drivers read as — {summ['vehicles_min_per_type']}+ vehicles per type, seed {summ['seed']}")
    for c in ("type", "model", "speedFactor", "tau [s]", "veh", "ĉ1 mean ± std", "ĉ2 mean ± std", "ĉ3 mean ± std"):
        t.add_column(c, justify="left" if c in ("type", "model") else "right")
    for r in summ["types"]:
        cells = [escape(r["driver_type"]), r["family"], f"{r['speed_factor']:g}", f"{r['tau']:g}", str(r["vehicles"])]
        for j in (1, 2, 3):
            m, sd = r[f"c_mu_hat_{j}_mean"], r[f"c_mu_hat_{j}_std"]
            cells.append(f"{m:.3f} ± {sd:.3f}" if sd is not None else f"{m:.3f}")
        t.add_row(*cells)
    console.print(t)

    def tau(v: float | None) -> str:
        return "-" if v is None else f"{v:+.3f}"

    console.print(f"Kendall tau-b over {len(summ['types'])} types: mean ĉ1 vs speedFactor "
                  f"{tau(summ['tau_c1_speed_factor'])} ({_ok(summ['goal_c1_met'])} >= {summ['goal_tau']:g}), "
                  f"mean ĉ2 vs tau {tau(summ['tau_c2_tau'])} ({_ok(summ['goal_c2_met'])} >= {summ['goal_tau']:g})",
                  highlight=False)
    if summ["types_short"]:
        console.print(f"warning: fewer than {vehicles} vehicles within {max_steps} steps for "
                      f"{', '.join(summ['types_short'])}; raise --max-steps", highlight=False)
    console.print(f"report in [bold]{escape(str(out_dir))}[/] (REPORT.md, drivers.png, types.csv, "
                  f"vehicles.csv, summary.json), {summ['wall_time_s'] / 60:.1f} min")

def _int_list(text: str, opt: str, low: int = 0) -> list[int]:
    try:
        vals = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"{opt} {text!r} is not a comma list of integers") from None
    if not vals or any(v < low for v in vals):
        raise ValueError(f"{opt} {text!r}; need a non-empty list of integers >= {low}")
    return _each_once(vals, opt, text)


def _float_list(text: str, opt: str) -> list[float]:
    import math

    try:
        vals = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"{opt} {text!r} is not a comma list of numbers") from None
    if not vals or any(not math.isfinite(v) or v < 0 for v in vals):
        raise ValueError(f"{opt} {text!r}; need a non-empty list of finite numbers >= 0")
    return _each_once(vals, opt, text)


@app.command("densities")
@errors_to_exit
def densities(
    densities_: str | None = typer.Option(None, "--densities", help="Arrival rates to sweep [veh/h per entry], comma list [default: 200,400,800,1200]."),
    noise: str | None = typer.Option(None, "--noise", "--noises", help="Observer noise levels [normalised units], comma list [default: 0]."),
    seeds: str | None = typer.Option(None, "--seeds", help="Simulation root seeds, comma list [default: 1001]."),
    net: list[str] | None = typer.Option(None, "--net", metavar="<path>", help="SUMO network (.net.xml); repeat for several; 'default' = the scenario's [default: the scenario's]."),
    steps: int | None = typer.Option(None, "--steps", help="Simulation steps per cell [steps] [default: the scenario's]."),
    config: str | None = typer.Option(None, "--config", "-c", help="Base scenario YAML or shipped name [default: default]."),
    policy_: Path | None = typer.Option(None, "--policy", help="policy.zip driving the controlled vehicles [default: the shipped policy]."),
    iin_: Path | None = typer.Option(None, "--iin", help="IIN model directory or iin.pt [default: the shipped LSTM IIN]."),
    min_steps: int | None = typer.Option(None, "--min-steps", help="Shortest observation counted in the accuracy [steps] [default: 50]."),
    quantiles: int | None = typer.Option(None, "--quantiles", help="Bins per character component in the behaviour table [default: 4]."),
    warmup: float | None = typer.Option(None, "--warmup", help="Simulated time left out of the traffic measures [s] [default: 0]."),
    sweep: Path | None = typer.Option(None, "--sweep", help="Sweep YAML (densities, noises, seeds, nets, steps, scenario, policy, iin, ...); options override its keys."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Sweep directory [default: runs/densities-<timestamp>]; rerun with the same one to resume."),
    workers: int = typer.Option(1, "--workers", "-j", help="Cells run in parallel [processes] (local), or CPUs of a local Ray instance."),
    backend: str = typer.Option("local", "--backend", help="local (processes on this machine) or ray."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address (with --backend ray) [default: start a local instance]."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Empty an --out that holds another sweep (or other files) and start over."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, only the summary."),
) -> None:
    """Sweep densities x noise x seeds x nets: IIN accuracy and traffic measures per cell.

    Each cell is a fresh simulation with the policy and the online IIN. Every finished
    cell is written at once to OUT/cells/; the end combines them into OUT/results.parquet
    (+ .csv), OUT/quantiles.parquet, OUT/vehicles.parquet, OUT/SUMMARY.md and plots.
    """

    from charsim.evaluation.sweep import run_sweep, sweep_from

    nets = None
    if net:
        nets = [None if n == "default" else n for n in net]
    spec = sweep_from(
        sweep,
        densities=_float_list(densities_, "--densities") if densities_ is not None else None,
        noises=_float_list(noise, "--noise") if noise is not None else None,
        seeds=_int_list(seeds, "--seeds", low=0) if seeds is not None else None,
        nets=nets, steps=steps, scenario=config,
        policy=str(policy_) if policy_ is not None else None,
        iin=str(iin_) if iin_ is not None else None,
        min_steps=min_steps, quantiles=quantiles,
        warmup_s=float(warmup) if warmup is not None else None,
    )
    out_dir = out or default_out_dir("densities-")
    on_interrupt(f"finished cells are kept in '{out_dir / 'cells'}'; rerun the same command "
                 "to resume")
    progress = Progress(TextColumn("[bold]eval densities[/]"), BarColumn(),
                        TextColumn("{task.completed}/{task.total} cells"), TextColumn("{task.fields[info]}", markup=False),
                        TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=quiet)
    task = None

    def on_progress(done: int, total: int, cell: str | None) -> None:
        nonlocal task
        if task is None:
            task = progress.add_task("cells", total=total, info=f"{done} already done" if done else "")
            progress.start()
        progress.update(task, completed=done, info=cell or "")

    try:
        res = run_sweep(spec, out_dir, workers=workers, backend=backend, address=address,
                        overwrite=overwrite, progress=on_progress)
    finally:
        if task is not None:
            progress.stop()
    r = res.results
    t = Table(title=f"density sweep — {len(r)} cells", caption=escape(
        "density [veh/h per entry]; acc / prior: accuracy of the IIN / of the prior guess; "
        "speed [m/s]; thru: throughput [veh/h]; coll/tp: collisions/teleports"), show_edge=False)
    for c in ("density", "noise", "seed", "net", "acc", "prior", "speed", "thru", "coll/tp"):
        t.add_column(c, justify="left" if c == "net" else "right",
                     overflow="fold" if c == "net" else "ellipsis", no_wrap=c != "net")

    def f(v: float, d: int = 3) -> str:
        return "-" if v != v else f"{v:.{d}f}"  # NaN: no vehicle scored

    for row in r.itertuples(index=False):
        t.add_row(f"{row.density:g}", f"{row.noise:g}", str(row.seed), escape(str(row.net)), f(row.accuracy_mean),
                  f(row.prior_accuracy_mean), f(row.mean_speed_mps, 2), f(row.throughput_veh_h, 0),
                  f"{row.collisions}/{row.teleports}")
    console.print(t)
    console.print(f"ran {res.ran} cells, skipped {res.skipped} already finished, in {res.wall_time_s:.1f} s; "
                  f"results in [bold]{escape(str(out_dir))}[/] (SUMMARY.md, results.parquet)")


@app.command("paper")
@errors_to_exit
def paper(
    train: Path | None = typer.Option(None, "--train", help="Dataset the variant IINs are trained on (.parquet) [default: generated]."),
    held_out: Path | None = typer.Option(None, "--held-out", help="Held-out dataset every method is scored on, seed not used in training [default: generated]."),
    lstm: Path | None = typer.Option(None, "--lstm", help="LSTM IIN of Table 1 / Figure 4 [default: the shipped one; --quick: trained]."),
    ff: Path | None = typer.Option(None, "--ff", help="Feed-forward IIN [default: the shipped one; --quick: trained]."),
    policy_model: Path | None = typer.Option(None, "--policy", help="Universal policy for IRC/VI [default: the data's, else shipped]."),
    quick: bool = typer.Option(False, "--quick", help="Small version of everything (a few minutes); not comparable to the paper."),
    out: Path = typer.Option(Path("paper_report"), "--out", "-o", help="Report directory (must be new or empty)."),
    seed: int = typer.Option(0, "--seed", help="Root seed (windows, noise, generated data, training), >= 0."),
    n: int | None = typer.Option(None, "--n", help="Inferences per cell [windows] [default: 1000; --quick: 200]."),
    noise: float | None = typer.Option(None, "--noise", help="Test noise sigma_test of Table 1, Figures 3-5 [normalised units] [default: 0]."),
    train_minutes: float | None = typer.Option(None, "--train-minutes", help="Budget of each IIN the report trains [min] [default: 10; --quick: 0.5]."),
    iin_config: Path | None = typer.Option(None, "--iin-config", help="YAML base config of the IINs the report trains (as 'charsim train iin --config')."),
    irc_k: int | None = typer.Option(None, "--irc-k", help="IRC gradient-ascent iterations k [default: 100; --quick: 30]."),
    workers: int | None = typer.Option(None, "--workers", "-j", help="Processes generating datasets [default: 1]."),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads for training and inference (timings are per this), >= 1."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out (only once the new report is complete)."),
    table1_only: bool = typer.Option(False, "--table1-only", help="Table 1 and Figure 4 only: skip Figures 2, 3, 5 (their IIN trainings)."),
) -> None:
    """Reproduce the paper: Table 1 (LSTM/FF IIN vs IRC vs VI) and Figures 2-5 into --out.

    Writes REPORT.md, the PNG figures and CSV/parquet of every number.
    """
    import math

    from charsim.evaluation.paper import make_config, quick_config
    from charsim.iin.train import load_iin_train_config

    import torch

    if seed < 0:
        raise ValueError(f"--seed {seed}; need an integer >= 0")
    if threads < 1:
        raise ValueError(f"--threads {threads}; need an integer >= 1")
    overrides = {"seed": seed, "n": n, "noise": noise, "train_minutes": train_minutes, "irc_k": irc_k,
                 "workers": workers, "figures": False if table1_only else None}
    checks = {"--n": (n, "an integer >= 2", lambda v: v >= 2),
              "--noise": (noise, "a finite number >= 0", lambda v: math.isfinite(v) and v >= 0),
              "--train-minutes": (train_minutes, "a finite number > 0", lambda v: math.isfinite(v) and v > 0),
              "--irc-k": (irc_k, "an integer >= 1", lambda v: v >= 1),
              "--workers": (workers, "an integer >= 1", lambda v: v >= 1)}
    for opt, (v, valid, ok) in checks.items():  # name the option, before any work starts
        if v is not None and not ok(v):
            raise ValueError(f"{opt} {v}; need {valid}")
    cfg = quick_config(**overrides) if quick else make_config({k: v for k, v in overrides.items() if v is not None})
    base = load_iin_train_config(iin_config) if iin_config is not None else None
    torch.set_num_threads(threads)
    argv = ["charsim eval paper"] + [f"{o} {v}" for o, v in (
        ("--train", train), ("--held-out", held_out), ("--lstm", lstm), ("--ff", ff), ("--policy", policy_model),
        ("--n", n), ("--noise", noise), ("--train-minutes", train_minutes), ("--iin-config", iin_config),
        ("--irc-k", irc_k), ("--workers", workers)) if v is not None] + (["--quick"] if quick else []) + (
        ["--table1-only"] if table1_only else []) + [
        f"--seed {seed}", f"--threads {threads}", f"--out {out}"]
    progress = Progress(TextColumn("[bold]eval paper[/]"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                        TextColumn("{task.fields[stage]}"), TimeElapsedColumn(), TimeRemainingColumn(), console=console)
    from charsim.evaluation.paper import paper_report

    task = None

    def on_progress(stage: str, done: int, total: int) -> None:
        nonlocal task
        if task is None:  # started by the first job: input errors print one line, no bar
            task = progress.add_task("paper", total=total, stage=stage)
            progress.start()
        progress.update(task, completed=done, total=total, stage=stage)

    try:
        summary = paper_report(out, cfg, train=train, held_out=held_out, lstm=lstm, ff=ff, policy=policy_model,
                               train_config=base, command=" ".join(argv), overwrite=overwrite,
                               progress=on_progress)
    finally:
        if task is not None:
            progress.stop()
    t = Table(title="Table 1 (ours) — accuracy mean ± 3 std, paper beside")
    for c in ("method", "l", "accuracy", "paper", "s/inference", "latency (B=1)", "online update"):
        t.add_column(c, justify="left" if c == "method" else "right")
    for r in summary["table1"]:
        if not r["in_paper"]:
            continue
        p = "" if r["paper_accuracy_mean"] is None else f"{r['paper_accuracy_mean']:.4f} ± {r['paper_accuracy_pm']:.4f}"
        t.add_row(r["method"], str(r["l"]), f"{r['accuracy_mean']:.4f} ± {r['accuracy_3std']:.4f}", p,
                  f"{r['seconds_per_inference']:.2e} s", f"{r['latency_s']:.2e} s",
                  "—" if r.get("online_update_s") is None else f"{r['online_update_s']:.2e} s")
    console.print(t)
    for k, v in summary["goals"].items():
        console.print(f"  {_ok(v)}  {k}")
    for k, v in summary.get("informative", {}).items():
        console.print(f"  ({'met' if v else 'not met'}, informative)  {k}")
    console.print(f"report in [bold]{escape(str(out))}[/] (REPORT.md) after {summary['wall_time_s']:.0f} s")
