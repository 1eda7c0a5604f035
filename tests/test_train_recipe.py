"""End-to-end checks of recipes/train.py and its configs at a tiny size."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before dm_control is imported: headless rendering for eval_video

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from torchrl_sileo.agents.trainer import EVAL_COLUMNS, OnlineTrainer
from torchrl_sileo.config import DMC_TASKS, register_configs, validate

ROOT = Path(__file__).resolve().parents[1]
TRAIN = [sys.executable, str(ROOT / "recipes" / "train.py")]
ENV = {
    **os.environ,
    "PYTHONPATH": str(ROOT),
    "OMP_NUM_THREADS": "1",
    "WANDB_MODE": "offline",
    "MUJOCO_GL": "egl",
}
FAST = ["budget=tiny", "progress=false", "eval_episodes=1"]


def _compose(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return OmegaConf.to_object(compose("train", overrides=list(overrides)))


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_defaults_are_the_published_settings():
    cfg = _compose()
    a, m = cfg.agent, cfg.model
    assert (cfg.task.action_repeat, cfg.task.episode_length, cfg.eval_episodes) == (2, 500, 10)
    assert (a.horizon, a.num_samples, a.num_elites, a.num_pi_trajs, a.iterations) == (3, 512, 64, 24, 6)
    assert (a.temperature, a.min_std, a.max_std, a.batch_size) == (0.5, 0.05, 2.0, 256)
    assert (a.consistency_coef, a.reward_coef, a.value_coef, a.rho) == (20.0, 0.1, 0.1, 0.5)
    assert (a.lr, a.enc_lr_scale, a.grad_clip_norm, a.tau) == (3e-4, 0.3, 20.0, 0.01)
    assert (m.num_bins, m.vmin, m.vmax, m.simnorm_dim, m.num_q, m.dropout) == (101, -10.0, 10.0, 8, 5, 0.01)
    assert (m.latent_dim, m.mlp_dim) == (512, 512)  # 5M
    one = _compose("model=1M").model
    assert (one.latent_dim, one.mlp_dim, one.enc_dim, one.num_q) == (128, 384, 256, 2)
    big = _compose("model=19M").model
    assert (big.latent_dim, big.mlp_dim, big.enc_dim, big.num_enc_layers) == (768, 1024, 1024, 3)


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_each_task_trains_and_evaluates(task, tmp_path):
    cfg = _compose(f"task={task}", *FAST, "steps=8", "seed_steps=6", "task.episode_length=5",
                   "checkpoint_every=0", "eval_every=8", "eval_at_start=false", f"run_dir={tmp_path}")  # fmt: skip
    trainer = OnlineTrainer(cfg)
    trainer.train()
    assert trainer.updates == 6 + 2  # the pre-training burst, then one update per agent step
    assert len(trainer.buffer) == 5  # the whole first episode; the second's 3 steps are held back
    (row,) = _rows(tmp_path / "eval.csv")
    assert list(row) == EVAL_COLUMNS and list(row)[:2] == ["step", "reward"]  # published columns first
    assert int(row["step"]) == 8 * 2 and int(row["agent_step"]) == 8  # env steps include the action repeat
    if task.startswith("dog"):  # 38 action dims: TD-MPC2 adds two planner iterations
        assert trainer.agent.planner.iterations == cfg.agent.iterations + 2


def test_several_envs_are_planned_as_one_batch(tmp_path):
    cfg = _compose(*FAST, "num_envs=2", "steps=12", "seed_steps=8", "task.episode_length=4", "checkpoint_every=0",
                   "eval_every=0", f"run_dir={tmp_path}")  # fmt: skip
    trainer = OnlineTrainer(cfg)
    trainer.train()
    assert (trainer.step, trainer.updates, len(trainer.buffer)) == (12, 12, 8)  # 2 x 2 steps held back
    sample = trainer.buffer.sample()
    assert sample.shape == (cfg.agent.batch_size, cfg.agent.horizon)
    episode, step = sample["episode"], sample["step_count"].squeeze(-1)
    assert (episode == episode[:, :1]).all() and (step.diff(dim=1) == 1).all()  # slices never cross episodes


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("task.name=cheetah-fly", "task.name must be one of"),
        ("steps=-5", "steps must be non-negative, got -5"),
        ("num_envs=0", "num_envs must be a positive integer, got 0"),
        ("agent.horizon=0", "agent.horizon must be a positive integer, got 0"),
        ("agent.num_elites=600", "agent.num_elites must be <= agent.num_samples"),
        ("logger.log_every=0", "logger.log_every must be a positive integer, got 0"),
        ("model.simnorm_dim=0", "model.simnorm_dim must be a positive integer, got 0"),
        ("model.num_enc_layers=0", "model.num_enc_layers must be a positive integer, got 0"),
        ("model.num_bins=1", "model.num_bins must be >= 2, got 1"),
        ("model.vmax=-20", r"model.vmax must be > model.vmin \(-10.0\), got -20.0"),
        ("num_threads=-1", "num_threads must be null .* or a positive integer, got -1"),
        ("num_threads=0", "num_threads must be null .* or a positive integer, got 0"),
        ("device=cuda:99", "device must be a CUDA device that torch finds"),
        ("device=banana", "device must be a torch device"),
        ("buffer_store=steps", r"buffer_store must be one of \('episode', 'step'\), got 'steps'"),
    ],
)
def test_bad_values_fail_at_start(override, match, tmp_path):
    cfg = _compose("logger=none", override, f"run_dir={tmp_path}")
    with pytest.raises(ValueError, match=f"^{match}"):
        OnlineTrainer(cfg)
    assert not (tmp_path / "checkpoint").exists()


def test_device_cuda_without_cuda_names_device(tmp_path):
    cfg = _compose("logger=none", "device=cuda", f"run_dir={tmp_path}")
    if torch.cuda.is_available():  # the setting is valid here: it must pass validation
        validate(cfg)
    else:
        with pytest.raises(
            ValueError, match=r"^device must be a CUDA device that torch finds \(it finds 0\)"
        ):
            validate(cfg)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["steps=-5"], "error: steps must be non-negative, got -5."),
        (["num_envs=0"], "error: num_envs must be a positive integer, got 0."),
        (
            ["resume=true", "run_dir={missing}"],
            "error: resume=true, but run_dir {missing} holds no checkpoint",
        ),
    ],
)
def test_the_recipe_reports_a_bad_setting_in_one_line(overrides, message, tmp_path):
    missing = tmp_path / "no-such-run"
    overrides = [o.format(missing=missing) for o in overrides]
    out = subprocess.run([*TRAIN, *FAST, *overrides, f"hydra.run.dir={tmp_path}/hydra"], env=ENV,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 1
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith(message.format(missing=missing))


@pytest.mark.parametrize(
    ("overrides", "backend"),
    [(["budget=tiny"], "none"), (["logger=wandb", "budget=tiny"], "wandb"), (["budget=tiny", "logger=csv"], "csv"),
     (["budget=demo"], "wandb"), ([], "wandb")],
)  # fmt: skip
def test_an_explicit_logger_wins_over_the_budget(overrides, backend):
    assert _compose(*overrides).logger.backend == backend


@pytest.mark.parametrize("override", ["task=cheetah-fly", "agent.horizn=3", "steps=many"])
def test_unknown_keys_and_options_fail_at_composition(override):
    with pytest.raises(ConfigCompositionException):
        _compose(override)


def test_multirun_two_seeds_with_local_launcher(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "recipes"))
    try:
        from train import main
    finally:
        sys.path.pop(0)
    monkeypatch.setattr(sys, "argv", ["train.py", "-m", "seed=1,2", "hydra/launcher=local", *FAST, "steps=8",
                                      "seed_steps=6", "eval_every=8", "eval_at_start=false", "checkpoint_every=0",
                                      f"hydra.sweep.dir={tmp_path}"])  # fmt: skip
    main()
    runs = sorted(tmp_path.glob("walker-walk/tdmpc2-tiny/seed*/eval.csv"))
    assert [p.parent.name for p in runs] == ["seed1", "seed2"]
    assert [_rows(p)[0]["seed"] for p in runs] == ["1", "2"]
    assert _rows(runs[0])[0]["reward"] != _rows(runs[1])[0]["reward"]  # two seeds, two runs


def test_eval_video(tmp_path):
    cfg = _compose(*FAST, "steps=6", "seed_steps=4", "task.episode_length=5", "checkpoint_every=0", "eval_every=6",
                   "eval_at_start=false", "eval_video=true", "logger=csv", f"run_dir={tmp_path}")  # fmt: skip
    OnlineTrainer(cfg).train()
    video = torch.load(tmp_path / "videos" / "eval_12.pt")
    assert video.dtype == torch.uint8 and video.shape[:2] == (5, 3)  # one frame per agent step, RGB
    assert video.float().std() > 0


def test_resume_inside_the_pretraining_burst(tmp_path, monkeypatch):
    """A run that dies in the pre-training burst resumes from its last in-burst checkpoint and finishes it.

    The burst starts at an episode boundary (2 episodes of 10 steps), so it is checkpointed."""
    args = [*FAST, "steps=24", "seed_steps=20", "task.episode_length=10", "checkpoint_every=5", "eval_every=0",
            f"run_dir={tmp_path}"]  # fmt: skip
    trainer = OnlineTrainer(_compose(*args))
    update = trainer.agent.update

    def dies_after_12(batch):
        if trainer.updates == 12:
            raise KeyboardInterrupt
        return update(batch)

    monkeypatch.setattr(trainer.agent, "update", dies_after_12)
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    saved = torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)
    assert (saved["step"], saved["updates"]) == (20, 10)
    trainer.close()
    resumed = OnlineTrainer(_compose(*args, "resume=true"))
    resumed.train()
    assert (resumed.step, resumed.updates) == (24, 20 + 4)
