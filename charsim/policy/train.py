"""Train the universal policy Π(a | o; c_mu, c_sigma) (paper Algorithm 1) with SB3 SAC.

Why SAC from Stable-Baselines3: the paper's update is a TD-error critic and a −Q actor,
which SAC (and TD3) are; SAC's entropy term keeps exploring across the whole character
box, and SB3 gives tested, checkpointable code. The only custom parts are the
:class:`~charsim.policy.vecenv.SlotVecEnv` (many vehicles of one SUMO simulation share
the policy) and its replay buffer that drops idle slots.

A training run directory holds ``train.yaml`` (the resolved config), ``tb/`` (TensorBoard),
``checkpoints/`` (``latest.zip`` + replay buffer, for ``--resume``), ``policy.zip`` (the
final model, no optimiser or buffer) and ``training.json`` (wall time, steps, returns).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field

from charsim import seeding
from charsim.config import ScenarioConfig, load_model, read_yaml_mapping
from charsim.errors import ConfigError, ModelError, OutputError

log = logging.getLogger(__name__)


class SacConfig(BaseModel):
    """SAC hyper-parameters (Stable-Baselines3 names)."""

    model_config = ConfigDict(extra="forbid")

    learning_rate: float = Field(3e-4, gt=0)
    """Adam step size [-]."""
    buffer_size: int = Field(400_000, ge=1000)
    """Replay buffer capacity [transitions]."""
    batch_size: int = Field(256, ge=8)
    """Minibatch size [transitions]."""
    gamma: float = Field(0.95, gt=0, lt=1)
    """Discount per decision [-] (0.95 at 0.5 s decisions: ~10 s horizon)."""
    tau: float = Field(0.005, gt=0, le=1)
    """Target network soft-update rate [-]."""
    gradient_steps: int = Field(2, ge=1)
    """Gradient steps per VecEnv step (one step = one decision of every slot) [-]."""
    learning_starts: int = Field(5000, ge=0)
    """Transitions of random actions before learning [transitions]."""
    net_arch: list[int] = Field(default_factory=lambda: [256, 256])
    """Hidden layers of actor and critics [units]."""
    ent_coef: str | float = "auto"
    """Entropy coefficient (``auto`` = learned)."""


class TrainConfig(BaseModel):
    """What ``charsim train policy`` runs."""

    model_config = ConfigDict(extra="forbid")

    scenario: ScenarioConfig = Field(default_factory=lambda: default_training_scenario())
    """The simulation experience comes from (network, rewards, decision interval...)."""
    steps: int = Field(400_000, ge=1)
    """Total transitions to collect, idle slots included [transitions]."""
    slots: int = Field(24, ge=1, le=256)
    """Controlled vehicles learning at a time in one simulation [veh]."""
    densities: list[float] = Field(default_factory=lambda: [200.0, 400.0, 600.0, 800.0])
    """Arrival rates drawn per simulation [veh/h per entry]."""
    seed: int = Field(0, ge=0)
    """Root seed (simulations, SAC, torch)."""
    checkpoint_every: int = Field(50_000, ge=1)
    """Transitions between checkpoints [transitions]."""
    threads: int = Field(1, ge=1)
    """torch CPU threads (SUMO runs in the same process) [-]."""
    sac: SacConfig = Field(default_factory=SacConfig)


def default_training_scenario() -> ScenarioConfig:
    """The scenario the shipped policy is trained on and deployed in.

    Single source: the ``scenario`` of ``charsim/models/policy.train.yaml`` (the shipped
    ``default`` scenario repeats it; a test keeps the two equal).
    """
    from importlib import resources

    from charsim.config import build_config

    path = Path(str(resources.files("charsim.models") / "policy.train.yaml"))
    data = read_yaml_mapping(path, "training config")
    return build_config(data["scenario"], source=str(path))


def training_scenario_of(model: str | Path | None) -> ScenarioConfig:
    """The scenario a policy was trained in: ``train.yaml`` of its run directory.

    Looks next to ``model`` (``RUN/policy.zip``) and one level up (a checkpoint
    ``RUN/checkpoints/step_*.zip``); the shipped policy (``None``) and a policy.zip
    without its run directory get :func:`default_training_scenario`. The reward the
    policy was trained for is what its returns must be scored with.
    """
    from charsim.config import build_config

    if model is not None:
        here = Path(model).resolve().parent
        for d in (here, here.parent):
            f = d / "train.yaml"
            if f.is_file():
                data = read_yaml_mapping(f, "training config")
                if isinstance(data.get("scenario"), dict):
                    return build_config(data["scenario"], source=str(f))
    return default_training_scenario()


def load_train_config(path: str | Path | None, **overrides: Any) -> TrainConfig:
    """Training config from YAML (or defaults) with ``None``-skipping overrides."""
    return load_model(TrainConfig, path, "training config", **overrides)


class _Progress:
    """SB3 callback: progress reports, periodic checkpoints, Ctrl-C-safe state."""

    def __init__(self, out: Path, every: int, report: Callable[[dict[str, Any]], None] | None,
                 start: int = 0) -> None:
        from stable_baselines3.common.callbacks import BaseCallback

        outer = self

        class CB(BaseCallback):
            def _on_step(self) -> bool:
                return outer._on_step(self.model)

        self.callback = CB()
        self.out = out
        self.every = every
        self.report = report
        # the next multiple of ``every`` after ``start`` (a resumed run has transitions already:
        # counting from ``every`` again saved a snapshot at each step until it caught up)
        self.next_ckpt = (start // every + 1) * every
        self.returns: list[float] = []
        self.outcomes: dict[str, int] = {}

    def _on_step(self, model: Any) -> bool:
        env = model.get_env()
        done = getattr(env, "completed", [])
        for rec in done:
            self.returns.append(rec["return"])
            self.outcomes[rec["outcome"]] = self.outcomes.get(rec["outcome"], 0) + 1
        done.clear()
        if model.num_timesteps >= self.next_ckpt:
            save_checkpoint(model, self.out)
            self.next_ckpt += self.every
        if self.report is not None:
            self.report({"steps": model.num_timesteps, "return": _recent(self.returns),
                         "outcomes": dict(self.outcomes)})
        return True


def _recent(xs: list[float], k: int = 100) -> float | None:
    return float(np.mean(xs[-k:])) if xs else None


def save_checkpoint(model: Any, out: Path) -> Path:
    """Save model + replay buffer under ``out/checkpoints`` (atomically replaced) and a snapshot ``step_<n>.zip``.

    Ctrl-C and SIGTERM wait until the checkpoint is written (:func:`charsim.io.interrupts_held`)."""
    from charsim.io import interrupts_held

    with interrupts_held():
        return _save_checkpoint(model, out)


def _save_checkpoint(model: Any, out: Path) -> Path:
    from charsim.io import atomic_path

    ck = out / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    with atomic_path(ck / "latest.zip", suffix=".zip") as tmp:
        model.save(tmp)
    with atomic_path(ck / "replay_buffer.pkl", suffix=".pkl") as tmp:
        model.save_replay_buffer(tmp)
    (ck / "steps.txt").write_text(f"{model.num_timesteps}\n")
    # policy-only snapshot per checkpoint (a few MB): lets one pick a checkpoint by
    # held-out evaluation instead of trusting the last one
    with atomic_path(ck / f"step_{model.num_timesteps:08d}.zip", suffix=".zip") as tmp:
        model.save(tmp, exclude=["replay_buffer"])
    return ck / "latest.zip"


def train_policy(tcfg: TrainConfig | None, out: str | Path, resume: bool = False,
                 report: Callable[[dict[str, Any]], None] | None = None,
                 steps: int | None = None) -> dict[str, Any]:
    """Train (or resume training) and write the run directory ``out``.

    Args:
        tcfg: the training config.
        out: run directory; must be new or empty unless ``resume``.
        resume: continue from ``out/checkpoints/latest.zip`` (config from ``out/train.yaml``;
            ``tcfg`` is then ignored).
        report: called after every VecEnv step with ``{"steps", "return", "outcomes"}``.
        steps: new total number of transitions (e.g. to extend a resumed run).

    Returns:
        The training summary (also written to ``out/training.json``). On Ctrl-C a
        checkpoint is saved first and the summary says ``"interrupted": true``.
    """
    import torch
    from stable_baselines3 import SAC

    from charsim.io import check_out_dir, clean_staging, write_json, write_text
    from charsim.policy.vecenv import SlotReplayBuffer, SlotVecEnv

    out = Path(out)
    if resume:
        ck = out / "checkpoints" / "latest.zip"
        if not ck.is_file():
            raise ModelError(f"cannot resume: no checkpoint at '{ck}'")
        for d in (out, out / "checkpoints"):  # a checkpoint a killed run was writing
            clean_staging(d)
        tcfg = load_train_config(out / "train.yaml", steps=steps)
    else:
        if tcfg is None:
            raise ConfigError("train_policy needs a TrainConfig unless resume=True")
        if steps is not None:
            tcfg = tcfg.model_copy(update={"steps": int(steps)})
        if out.is_dir() and any(out.iterdir()):  # there is no --overwrite: say what to do
            what = (f"continue it with --resume {out}" if (out / "train.yaml").is_file()
                    else "remove it first")
            raise OutputError(f"output directory '{out}' already exists and is not empty; "
                              f"choose another --out, or {what}")
        check_out_dir(out)  # fails before SUMO starts: a full disk or a read-only --out
    torch.set_num_threads(tcfg.threads)
    torch.manual_seed(seeding.torch_seed(tcfg.seed))
    env = SlotVecEnv(tcfg.scenario, slots=tcfg.slots, densities=tcfg.densities, seed=tcfg.seed)
    s = tcfg.sac
    try:  # an error or Ctrl-C while setting up stops SUMO and writes nothing
        if resume:
            model = SAC.load(out / "checkpoints" / "latest.zip", env=env, device="cpu",
                             tensorboard_log=str(out / "tb"))
            rb = out / "checkpoints" / "replay_buffer.pkl"
            if rb.is_file():
                model.load_replay_buffer(rb)
        else:
            model = SAC(
                "MlpPolicy", env, learning_rate=s.learning_rate, buffer_size=s.buffer_size,
                batch_size=s.batch_size, gamma=s.gamma, tau=s.tau, train_freq=1,
                gradient_steps=s.gradient_steps, learning_starts=s.learning_starts,
                ent_coef=s.ent_coef, replay_buffer_class=SlotReplayBuffer,
                policy_kwargs={"net_arch": list(s.net_arch)}, tensorboard_log=str(out / "tb"),
                seed=tcfg.seed, device="cpu", verbose=0,
            )
            out.mkdir(parents=True, exist_ok=True)
            write_text(out / "train.yaml", yaml.safe_dump(tcfg.model_dump(mode="json"), sort_keys=False))
    except BaseException:
        env.close()
        raise
    start_steps = model.num_timesteps
    prog = _Progress(out, tcfg.checkpoint_every, report, start=start_steps)
    t0 = time.time()
    interrupted = False
    try:
        if tcfg.steps <= start_steps:
            raise ConfigError(f"run '{out}' already has {start_steps} transitions; "
                              f"give --steps larger than that to continue")
        model.learn(total_timesteps=tcfg.steps - start_steps if resume else tcfg.steps,
                    callback=prog.callback, reset_num_timesteps=not resume, tb_log_name="sac",
                    progress_bar=False)
    except KeyboardInterrupt:
        interrupted = True
        log.info("interrupted at %d transitions; saving a checkpoint", model.num_timesteps)  # the CLI says it
    finally:
        save_checkpoint(model, out)
        env.close()
    wall = time.time() - t0
    prev = {}
    if resume and (out / "training.json").is_file():
        prev = json.loads((out / "training.json").read_text())
    summary = {
        "steps": int(model.num_timesteps),
        "wall_time_s": round(wall + float(prev.get("wall_time_s", 0.0)), 1),
        "interrupted": interrupted,
        "recent_return": _recent(prog.returns),
        "outcomes": prog.outcomes,
        "seed": tcfg.seed,
        "torch_threads": tcfg.threads,
    }
    if not interrupted:
        from charsim.io import atomic_path

        with atomic_path(out / "policy.zip", suffix=".zip") as tmp:
            model.save(tmp, exclude=["replay_buffer"])
    write_json(out / "training.json", summary)
    return summary
