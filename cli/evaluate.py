"""``charsim eval ...``: measure the policy against its bar."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from charsim.cli.common import console, errors_to_exit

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
    min_steps: int = typer.Option(200, "--min-steps", help="Shortest trajectory in the correlations [steps]."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Write the report as JSON here."),
) -> None:
    """Spearman rho of character vs behaviour, universality (c vs random c'), success rate.

    Prints the measured bar of the universal-policy issue and whether it is met.
    """
    from charsim.cli.run import resolve_config
    from charsim.config import override
    from charsim.io import write_json
    from charsim.policy.controller import PolicyController
    from charsim.policy.evaluate import evaluate_policy
    from charsim.policy.train import default_training_scenario

    cfg = resolve_config(config) if config else default_training_scenario()
    cfg = override(cfg, **{"demand.density": density if density is not None else 400.0,
                           "demand.controlled_share": controlled_share,
                           "sim.steps": steps, "control.controller": "policy",
                           "control.model": str(model) if model else None})
    try:
        seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds {seeds!r} is not a comma list of integers") from None
    ctrl = PolicyController(model)
    progress = Progress(TextColumn("[bold]{task.fields[stage]}[/]"), BarColumn(),
                        TextColumn("{task.completed}/{task.total} simulations"), TimeElapsedColumn(),
                        TimeRemainingColumn(), console=console)
    with progress:
        task = progress.add_task("eval", total=3 * len(seed_list), stage="eval")
        rep = evaluate_policy(cfg, ctrl, seed_list, min_steps=min_steps,
                              progress=lambda st, k, n: progress.update(task, completed=k, stage=st))
    t = Table(title=f"universal policy — density {rep['density']:g} veh/h per entry")
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_column("bar")
    b = rep["bar"]
    t.add_row("trajectories (>= min steps)", str(rep["trajectories"]), _ok(b["trajectories>=200"]) + " >= 200")
    t.add_row("rho(c1, mean speed)", f"{rep['rho_c1_speed']:.3f}", _ok(b["rho_c1_speed>=0.5"]) + " >= 0.5")
    t.add_row("rho(c2, mean time gap)", f"{rep['rho_c2_time_gap']:.3f}", _ok(b["rho_c2_time_gap>=0.3"]) + " >= 0.3")
    t.add_row("rho(c3, accel std)", f"{rep['rho_c3_accel_std']:.3f}", _ok(b["rho_c3_accel_std<=-0.3"]) + " <= -0.3")
    lo, hi = rep["universality_ci95"]
    t.add_row("return gain c vs c' (pairs)", f"{rep['universality_mean_gain']:.3f} [{lo:.3f}, {hi:.3f}] ({rep['universality_pairs']})",
              _ok(b["universal_ci_above_0"]) + " CI > 0")
    t.add_row("success (arrived, no crash)", f"{rep['success_rate_controlled']:.3f}", _ok(b["success>=0.95"]) + " >= 0.95")
    t.add_row("collision rate: policy / SUMO", f"{rep['collision_rate_controlled']:.3f} / {rep['collision_rate_background']:.3f}", "")
    console.print(t)
    console.print("bar met" if rep["bar_met"] else "bar NOT met")
    if out is not None:
        write_json(out, rep)
    else:
        console.print_json(json.dumps(rep))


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
    robust_length: int = typer.Option(100, "--robust-length", help="Window length of the robustness curve [steps]."),
    seed: int = typer.Option(0, "--seed", help="Seed of the windows and the test noise."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Write the report as JSON here."),
) -> None:
    """Accuracy of an IIN at several l and sigma_test, MSE vs the prior guess, R^2, c_sigma error.

    Prints the measured bar of the IIN issue and whether it is met.
    """
    from charsim.iin.data import read_pairs
    from charsim.iin.model import check_compatible, load_iin, shipped_iin_path
    from charsim.iin.report import iin_report
    from charsim.io import write_json

    ls = _int_list(lengths, "--lengths", low=1)
    ns = _float_list(noises, "--noises")
    if n < 1:
        raise ValueError(f"--n {n}; need >= 1 inferences")
    net = load_iin(model if model is not None else shipped_iin_path("lstm"))
    ts = read_pairs(data)
    check_compatible(net, ts.obs_dim, ts.act_dim, source=f"dataset '{data}'")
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
        console.print(f"  {_ok(v)}  {k}")
    console.print("bar met" if rep["bar_met"] else "bar NOT met")
    if out is not None:
        write_json(out, rep)


def _int_list(text: str, opt: str, low: int = 0) -> list[int]:
    try:
        vals = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"{opt} {text!r} is not a comma list of integers") from None
    if not vals or any(v < low for v in vals):
        raise ValueError(f"{opt} {text!r}; need a non-empty list of integers >= {low}")
    return vals


def _float_list(text: str, opt: str) -> list[float]:
    import math

    try:
        vals = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"{opt} {text!r} is not a comma list of numbers") from None
    if not vals or any(not math.isfinite(v) or v < 0 for v in vals):
        raise ValueError(f"{opt} {text!r}; need a non-empty list of finite numbers >= 0")
    return vals
