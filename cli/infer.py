"""``charsim infer``: offline IIN inference on a recorded dataset."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape

from charsim import schema
from charsim.cli.common import console, errors_to_exit, warn


def register(app: typer.Typer) -> None:
    @app.command("infer")
    @errors_to_exit
    def infer(
        data: Path = typer.Option(..., "--data", "-d", help="Dataset (.parquet from 'charsim data generate')."),
        out: Path = typer.Option(..., "--out", "-o", help="Estimates file [.parquet], written atomically."),
        model: Path | None = typer.Option(None, "--model", "-m", help="IIN model directory or iin.pt [default: the shipped LSTM IIN]."),
        noise: float = typer.Option(0.0, "--noise", help="Observer noise added to observations and actions [normalised units], >= 0."),
        noise_action: float | None = typer.Option(None, "--noise-action", help="Noise on the actions [normalised units] [default: --noise]."),
        window: int | None = typer.Option(None, "--window", help="Average only the last WINDOW per-step outputs [steps] [default: all]."),
        seed: int = typer.Option(0, "--seed", help="Seed of the observer noise."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
    ) -> None:
        """Infer every vehicle's character, step by step, from a recorded dataset.

        Writes one row per vehicle and step: traj_id, vehicle_id, step, c_mu_hat_1..3,
        c_sigma_hat_1..3 (the estimate after that step from the trajectory's first step:
        the running average of the per-step outputs, paper Algorithm 3, or the latest
        output for an IIN with readout last, as the shipped LSTM), and prints the accuracy
        of the final estimates.
        """
        import numpy as np

        from charsim.errors import ConfigError
        from charsim.iin.data import read_pairs
        from charsim.iin.infer import infer_frame
        from charsim.iin.model import load_iin, noise_warning, shipped_iin_path
        from charsim.io import check_out_file, write_parquet

        if noise < 0:
            raise ConfigError(f"--noise {noise}; need >= 0")
        if noise_action is not None and noise_action < 0:
            raise ConfigError(f"--noise-action {noise_action}; need >= 0")
        if window is not None and window < 1:
            raise ConfigError(f"--window {window}; need >= 1 steps")
        if seed < 0:
            raise ConfigError(f"--seed {seed}; need >= 0")
        check_out_file(out, overwrite, suffix=".parquet")  # before the work: a bad --out loses nothing
        net = load_iin(model if model is not None else shipped_iin_path("lstm"))
        if window is not None and net.spec.readout == "last":
            raise ConfigError(f"--window {window} averages the last per-step outputs, but this IIN "
                              "reads its estimate from its latest output (readout 'last', as the "
                              "shipped LSTM); leave --window out, or give a --model with readout "
                              "'mean'")
        other = noise_warning(net, noise, noise if noise_action is None else noise_action,
                              "--model")
        if other is not None:
            warn(other)
        ts = read_pairs(data)
        df = infer_frame(net, ts, noise=noise, noise_action=noise_action, seed=seed, window=window)
        write_parquet(out, df)
        last = ts.starts + ts.lengths - 1
        mu_hat = df[schema.mu_hat_cols(net.n)].to_numpy()[last]
        space = net.spec.space()
        acc = space.accuracy(ts.mu, mu_hat)
        prior = space.accuracy(ts.mu, np.broadcast_to(space.prior_mean(), ts.mu.shape))
        console.print(f"{len(ts)} trajectories, {len(df):,} rows -> [bold]{escape(str(out))}[/]; accuracy of the "
                      f"final estimates {acc.mean():.4f} (prior-mean guess {prior.mean():.4f})")

    _ = infer
