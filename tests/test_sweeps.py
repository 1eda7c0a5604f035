"""Sweeps of recipes/train.py: one folder per setting, one wandb group per sweep, the pruning sweep config."""

from __future__ import annotations

import struct
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf
from wandb.proto import wandb_internal_pb2

from tests.test_train_recipe import ENV, TRAIN, _compose, _rows
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.config import sweep_setting_dirname
from torchrl_sileo.plotting import summarize_sweep

# A SILEO run that prunes, at the size of tests/test_sileo_agent.py's runs.
TINY_SILEO = ["budget=tiny", "progress=false", "steps=48", "seed_steps=16", "task.episode_length=12",
              "eval_every=48", "eval_at_start=false", "checkpoint_every=0", "agent.skills.pretrain_steps=32",
              "agent.skills.prune_every=8", "agent.skills.prune_buffer_size=40", "agent.skills.num_primitives=3",
              "agent.skills.max_skills=16", "agent.skills.max_length=3"]  # fmt: skip


def _wandb_run_group(run_dir: Path, wait_s: float = 60.0) -> str:
    """The group in the run record of the offline wandb run under ``run_dir``, read from its ``.wandb`` log.

    The file is a LevelDB-style log (a 7-byte header, then 32 KiB blocks of records, each a 7-byte header:
    crc32, little-endian length, type 1 full / 2 first / 3 middle / 4 last) of ``wandb_internal_pb2.Record``s.
    wandb's service process writes it asynchronously, also after ``finish()`` returns on a loaded machine, so
    the file is read again until the run record is there (at most ``wait_s`` seconds).
    """
    deadline = time.monotonic() + wait_s
    while True:
        group = _read_run_group(run_dir)
        if group is not None or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert group is not None, f"no run record in the wandb log under {run_dir} after {wait_s} s"
    return group


def _read_run_group(run_dir: Path) -> str | None:
    paths = list(run_dir.glob("wandb/offline-run-*/run-*.wandb"))
    if len(paths) != 1:
        return None
    data = paths[0].read_bytes()
    assert data[:4] == b":W&B", data[:7]
    pos, block, chunks = 7, 32 * 1024, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a header is padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        chunks += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(chunks)
            chunks = b""
            if record.WhichOneof("record_type") == "run":
                return record.run.run_group
    return None


def test_two_point_pruning_sweep_with_the_local_launcher(tmp_path):
    """``-m +sweep=pruning`` with one knob at two values: two folders, two runs, one wandb group."""
    sweep = tmp_path / "pruning-test"
    subprocess.run(
        [*TRAIN, "-m", "+sweep=pruning", "hydra/launcher=local", "seed=1", "agent.skills.deviation=1.0,3.0",
         "logger.backend=wandb", *TINY_SILEO, f"hydra.sweep.dir={sweep}"],
        env=ENV, check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    runs = sorted(p.parent for p in sweep.glob("walker-walk/sileo-tiny/*/seed1/eval.csv"))
    assert [p.parent.name for p in runs] == [
        f"agent.skills.deviation={d},agent.skills.prune_buffer_size=40,agent.skills.prune_every=8"
        for d in ("1.0", "3.0")
    ]  # the swept keys only: the sweep's three knobs (replaced here by one value or two), seed in the path
    overrides = [set(yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())) for run in runs]
    assert overrides[0] ^ overrides[1] == {"agent.skills.deviation=1.0", "agent.skills.deviation=3.0"}
    for run, deviation in zip(runs, (1.0, 3.0), strict=True):
        config = OmegaConf.load(run / ".hydra" / "config.yaml")
        assert (config.agent.name, config.agent.skills.deviation) == ("sileo", deviation)
        (row,) = _rows(run / "eval.csv")
        assert int(row["agent_step"]) == 48
        assert float(_rows(run / "skills.csv")[-1]["skills/primitives"]) >= 1  # it pruned
        assert _wandb_run_group(run) == "pruning-test"  # the sweep dir's name
    summary = summarize_sweep(sweep, skills=True)  # recipes/plot.py sweep
    assert [(r["agent.skills.deviation"], r["seeds"]) for r in summary.rows] == [("1.0", 1), ("3.0", 1)]
    assert [r["reward_mean"] for r in summary.rows] == [
        float(_rows(run / "eval.csv")[-1]["reward"]) for run in runs
    ]
    ends = [_rows(run / "skills.csv")[-1] for run in runs]
    assert [r["composites_mean"] for r in summary.rows] == [float(e["skills/composites"]) for e in ends]


def test_an_explicit_group_reaches_wandb(tmp_path):
    cfg = _compose("agent=tdmpc2", "budget=tiny", "logger.backend=wandb", "logger.group=ablation-7",
                   "steps=4", "seed_steps=4", "task.episode_length=5", "eval_every=0", "checkpoint_every=0",
                   "progress=false", f"run_dir={tmp_path}")  # fmt: skip
    trainer = OnlineTrainer(cfg)
    try:
        assert trainer.logger.experiment.group == "ablation-7"
    finally:
        trainer.logger.experiment.finish()
    assert _wandb_run_group(tmp_path) == "ablation-7"


@pytest.mark.parametrize("group", ["", "g" * 129])
def test_bad_group_fails_at_start(group, tmp_path):
    with pytest.raises(ValueError, match="logger.group must be null or a string of 1 to 128 characters"):
        OnlineTrainer(_compose("budget=tiny", f"logger.group='{group}'", f"run_dir={tmp_path}"))


def test_setting_dirname_names_the_swept_keys_only(tmp_path):
    OmegaConf.save({"hydra": {"overrides": {"task": ["seed=1,2", "+sweep=pruning", "budget=tiny",
                                                     "agent.skills.deviation=1.0,3.0"]}}},
                   tmp_path / "multirun.yaml")  # fmt: skip
    job = [
        "seed=2",
        "+sweep=pruning",
        "budget=tiny",
        "agent.skills.deviation=3.0",
        "agent.skills.prune_every=8",
    ]
    params = {"seed": "1,2,3", "agent.skills.prune_every": "25000,50000"}
    assert sweep_setting_dirname(str(tmp_path), job, params) == (
        "agent.skills.deviation=3.0,agent.skills.prune_every=8"
    )
    assert sweep_setting_dirname(str(tmp_path), ["seed=2", "budget=tiny"]) == "."
    # no multirun.yaml: every override but the excluded ones, "/" kept out of the name
    assert sweep_setting_dirname(str(tmp_path / "none"), ["seed=2", "budget=tiny", "run_dir=/a/b",
                                                          "task.name=walker-run", "eval_every=7", "note=a/b"]) == (
        "budget=tiny,eval_every=7,note=a_b"
    )  # fmt: skip
    long = f"agent.skills.sphere_map={'s' * 190}"
    names = {sweep_setting_dirname(str(tmp_path / "none"), [long, f"steps={s}"]) for s in (1, 2)}
    assert len(names) == 2 and all(len(n) == 200 for n in names)  # cut, and still distinct
