"""Checkpoints of the train recipe: a killed and resumed run equals an uninterrupted one; bad checkpoints fail."""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from tests.test_train_recipe import ENV, FAST, TRAIN, _compose, _rows
from torchrl_sileo.agents.checkpoints import config_differences
from torchrl_sileo.agents.registry import unused_settings
from torchrl_sileo.agents.trainer import MANIFEST, CheckpointError, OnlineTrainer
from torchrl_sileo.config import AgentConfig

# Columns and logged series that measure time: they differ between any two runs.
TIMED = {"wall_time", "skills/planner_time_s"}


def _outputs(run_dir: Path) -> dict[str, list]:
    """Every csv output of a run (eval, skills, csv logger) without its timing columns and series."""
    out = {}
    for name in ("eval.csv", "skills.csv"):
        if (run_dir / name).exists():
            out[name] = [{k: v for k, v in row.items() if k not in TIMED} for row in _rows(run_dir / name)]
    for path in sorted((run_dir / "logs").rglob("*.csv")):
        series = path.relative_to(run_dir / "logs").as_posix()
        if "/time/" not in series and "planner_time_s" not in series:
            out[series] = path.read_text().splitlines()
    return out


def _flat(state: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in state.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _assert_same_agent(a: dict, b: dict) -> None:
    """Every entry of two agents' state_dicts is equal (tensors bit for bit), but the wall-clock seconds that the
    skill policy has spent planning."""
    a, b = _flat(a), _flat(b)
    assert a.keys() == b.keys()
    for key, value in a.items():
        if key.endswith("planning_time"):
            continue
        same = torch.equal(value, b[key]) if isinstance(value, torch.Tensor) else value == b[key]
        assert same, key


def _assert_same_buffer(a, b) -> None:
    assert len(a) == len(b)
    x, y = a[:], b[:]
    for key in x.keys(True, True):
        assert torch.equal(x[key], y[key]), key


def _dies_at(trainer: OnlineTrainer, step: int):
    """The agent's update, raising KeyboardInterrupt (a simulated kill) once the trainer reaches ``step``."""
    update = trainer.agent.update

    def dies(batch):
        if trainer.step >= step:
            raise KeyboardInterrupt
        return update(batch)

    return dies


def _agent_steps(path: Path) -> list[int]:
    """The agent steps of the complete rows of an eval.csv that may be being written."""
    if not path.exists():
        return []
    lines = path.read_text().splitlines(keepends=True)
    return [int(row["agent_step"]) for row in csv.DictReader(line for line in lines if line.endswith("\n"))]


def _saved_step(run_dir: Path) -> int:
    return torch.load(run_dir / "checkpoint" / "state.pt", weights_only=False)["step"]


# Two envs (a ParallelEnv: the random states come from the worker processes; episodes end every 20 agent
# steps, so the updates start there, when the buffer receives its first episodes: 10 + 20 updates), TD-MPC2
# with the rotation dynamics in one env (its first episode ends at 10: 10 + 30 updates; the Cayley basis is
# recomputed from the restored parameters, so the resumed planner plans as the uninterrupted one), and SILEO
# killed after the checkpoint that follows its first pruning, before its second. That pruning is due at 40, but
# the buffer then holds only the first episode, all in the seed phase (30 steps): it comes at 50, when the second
# episode ends; the next at 70.
KILLED = {  # overrides, steps, the step of the kill, updates, the first and the last pruning
    "tdmpc2-two-envs": (["agent=tdmpc2", "num_envs=2", "task.episode_length=10", "seed_steps=10"], 40, 30, 30,
                        None),
    "tdmpc2-rotation": (["agent=tdmpc2", "agent.dynamics=rotation", "task.episode_length=10", "seed_steps=10"],
                        40, 30, 40, None),
    "tdmpc2-state-rotation": (["agent=tdmpc2", "agent.dynamics=state_rotation", "task.episode_length=10",
                               "seed_steps=10"], 40, 30, 40, None),
    "sileo-between-prunings": (["agent=sileo", "agent.skills.pretrain_steps=40", "agent.skills.prune_every=20",
                                "agent.skills.num_primitives=3"], 80, 65, 80, (50, 70)),
    # the same on TD-MPC2's latent, with the rotations learned by gradient (their optimiser resumes too)
    "sileo-latent-between-prunings": (["agent=sileo", "agent.dynamics_space=latent", "agent.skills.latent_learner=generators",
                                       "agent.skills.pretrain_steps=40",
                                       "agent.skills.prune_every=20", "agent.skills.num_primitives=3",
                                       "agent.skills.min_transitions=2"], 80, 65, 80, (50, 70)),
    # the closed form in a shared subspace (its basis refitted at each pruning)
    "sileo-latent-subspace-between-prunings": (["agent=sileo", "agent.dynamics_space=latent",
                                                "agent.skills.subspace_dim=4", "agent.skills.pretrain_steps=40",
                                                "agent.skills.prune_every=20", "agent.skills.num_primitives=3",
                                                "agent.skills.min_transitions=2"], 80, 65, 80, (50, 70)),
    # the same with its rotations tuned on the reward after each pruning and the held-out episodes (the fourth, from
    # 75) out of TD-MPC2's updates too; every step stored at once, so that the prunings (40, 60, 80) see the running
    # episode and those at 60 and 80, after the resume from 50, tune on its skill-phase steps
    "sileo-latent-reward-tuned-between-prunings": (["agent=sileo", "agent.dynamics_space=latent",
                                                    "agent.skills.subspace_dim=4", "agent.skills.pretrain_steps=40",
                                                    "agent.skills.prune_every=20", "agent.skills.num_primitives=3",
                                                    "agent.skills.min_transitions=2", "agent.skills.reward_tune_steps=5",
                                                    "agent.skills.holdout_world_model=true",
                                                    "agent.skills.holdout_every=4", "buffer_store=step"],
                                                   80, 65, 80, (40, 80)),
    # rotations over a learned sphere of the latent, trained at each pruning (its model kept from one to the next)
    "sileo-latent-learned-sphere-between-prunings": (["agent=sileo", "agent.dynamics_space=latent",
                                                      "agent.skills.latent_learner=learned_sphere",
                                                      "agent.skills.sphere_dim=6", "agent.skills.sphere_hidden=16",
                                                      "agent.skills.sphere_steps=5", "agent.skills.pretrain_steps=40",
                                                      "agent.skills.prune_every=20", "agent.skills.num_primitives=3",
                                                      "agent.skills.holdout_world_model=true",
                                                      "agent.skills.holdout_every=4", "buffer_store=step"],
                                                     80, 65, 80, (40, 80)),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(KILLED))
def test_a_killed_and_resumed_run_equals_an_uninterrupted_one(name, tmp_path, monkeypatch):
    overrides, steps, kill, updates, prunings = KILLED[name]
    args = [*FAST, f"steps={steps}", "eval_every=10", "checkpoint_every=20", "logger=csv", "logger.log_every=1",
            *overrides]  # fmt: skip
    whole = OnlineTrainer(_compose(*args, f"run_dir={tmp_path / 'whole'}"))
    whole.train()
    whole.close()

    killed = OnlineTrainer(_compose(*args, f"run_dir={tmp_path / 'killed'}"))
    monkeypatch.setattr(killed.agent, "update", _dies_at(killed, kill))
    with pytest.raises(KeyboardInterrupt):
        killed.train()
    killed.close()
    saved = _saved_step(tmp_path / "killed")
    after = [r for r in _rows(tmp_path / "killed" / "eval.csv") if int(r["agent_step"]) >= saved]
    assert saved < kill and after, "the kill must lose steps and leave rows written after the checkpoint"

    resumed = OnlineTrainer(_compose(*args, f"run_dir={tmp_path / 'killed'}", "resume=true"))
    assert (
        resumed.step == saved and resumed.replay.pending is None
    )  # at an episode boundary: nothing held back
    # restored but not yet written to: the rows after the checkpoint are still there (a reader loses nothing)
    assert [r for r in _rows(tmp_path / "killed" / "eval.csv") if int(r["agent_step"]) >= saved] == after
    if prunings:
        assert resumed.agent.last_prune == prunings[0]
    resumed.train()
    resumed.close()
    assert (resumed.step, resumed.updates) == (whole.step, whole.updates) == (steps, updates)
    if prunings:
        assert whole.agent.last_prune == resumed.agent.last_prune == prunings[1]
    assert _outputs(tmp_path / "killed") == _outputs(tmp_path / "whole")
    assert [int(r["agent_step"]) for r in _rows(tmp_path / "killed" / "eval.csv")] == list(
        range(0, steps + 1, 10)
    )
    _assert_same_agent(whole.agent.state_dict(), resumed.agent.state_dict())
    _assert_same_buffer(whole.buffer, resumed.buffer)


def test_a_run_killed_by_sigkill_and_resumed_equals_an_uninterrupted_one(tmp_path):
    """The recipe in a subprocess, SIGKILLed once it has written rows after a checkpoint, then resumed."""
    args = [*FAST, "steps=80", "eval_every=20", "checkpoint_every=20", "logger=csv", "logger.log_every=1"]
    run = tmp_path / "killed"
    proc = subprocess.Popen([*TRAIN, *args, f"run_dir={run}", f"hydra.run.dir={tmp_path}/hydra"], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 180
    try:  # the first checkpoint is at step 25 (the first episode boundary after step 20)
        while time.monotonic() < deadline and proc.poll() is None:
            if max(_agent_steps(run / "eval.csv"), default=0) >= 40:
                break
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed = torch.load(run / "checkpoint" / "state.pt", weights_only=False)
    assert 25 <= killed["step"] < 80, "the run must be killed mid-way"
    trainer = OnlineTrainer(_compose(*args, f"run_dir={run}", "resume=true"))
    assert (trainer.step, trainer.updates, len(trainer.buffer)) == (killed["step"], killed["updates"],
                                                                      killed["step"])  # fmt: skip
    trainer.train()
    whole = OnlineTrainer(_compose(*args, f"run_dir={tmp_path / 'whole'}"))
    whole.train()
    assert trainer.step == whole.step == 80 and trainer.updates == whole.updates == 80
    assert [int(r["agent_step"]) for r in _rows(run / "eval.csv")] == list(range(0, 81, 20))  # no repeat
    assert _outputs(run) == _outputs(tmp_path / "whole")
    _assert_same_agent(whole.agent.state_dict(), trainer.agent.state_dict())
    _assert_same_buffer(whole.buffer, trainer.buffer)


# --- checkpoint files ----------------------------------------------------------------------------------------
ARGS = [*FAST, "eval_every=0", "checkpoint_every=20"]


def test_a_kill_while_a_checkpoint_is_written_keeps_the_previous_one(tmp_path, monkeypatch):
    import torchrl_sileo.agents.checkpoints as checkpoints

    trainer = OnlineTrainer(_compose(*ARGS, "steps=50", f"run_dir={tmp_path}"))
    write = checkpoints._write_manifest
    calls = []

    def dies_on_the_second(folder):  # the kill comes after the files of checkpoint.tmp, before its manifest
        calls.append(folder)
        if len(calls) == 2:
            raise KeyboardInterrupt
        write(folder)

    monkeypatch.setattr(checkpoints, "_write_manifest", dies_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    trainer.close()
    assert (tmp_path / "checkpoint.tmp" / "state.pt").exists() and not (
        tmp_path / "checkpoint.tmp" / MANIFEST
    ).exists()
    assert _saved_step(tmp_path) == 25  # the previous checkpoint, whole
    monkeypatch.undo()
    resumed = OnlineTrainer(_compose(*ARGS, "steps=50", f"run_dir={tmp_path}", "resume=true"))
    assert resumed.step == 25
    resumed.train()
    assert _saved_step(tmp_path) == 50 and not (tmp_path / "checkpoint.tmp").exists()


@pytest.fixture(scope="module")
def two_checkpoints(tmp_path_factory) -> tuple[Path, Path]:
    """A run's checkpoints at step 25 (a copy) and at step 50 (its end)."""
    root = tmp_path_factory.mktemp("two")
    trainer = OnlineTrainer(_compose(*ARGS, "steps=50", f"run_dir={root / 'run'}"))
    save = trainer.save

    def save_and_copy_the_first():
        save()
        if not (root / "at25").exists():
            shutil.copytree(root / "run" / "checkpoint", root / "at25")

    trainer.save = save_and_copy_the_first
    trainer.train()
    trainer.close()
    assert (
        _saved_step(root / "run") == 50
        and torch.load(root / "at25" / "state.pt", weights_only=False)["step"] == 25
    )
    return root / "at25", root / "run" / "checkpoint"


@pytest.mark.parametrize(("tmp_has_manifest", "step"), [(True, 50), (False, 25)])
def test_a_kill_between_the_renames_resumes_from_the_newest_complete_checkpoint(
    tmp_has_manifest, step, two_checkpoints, tmp_path, caplog
):
    at25, at50 = two_checkpoints
    shutil.copytree(at25, tmp_path / "checkpoint.old")  # save() renamed checkpoint to checkpoint.old ...
    shutil.copytree(at50, tmp_path / "checkpoint.tmp")  # ... and was killed before renaming checkpoint.tmp
    if not tmp_has_manifest:  # (not a state save() leaves; the older one is then the complete one)
        (tmp_path / "checkpoint.tmp" / MANIFEST).unlink()
    trainer = OnlineTrainer(_compose(*ARGS, "steps=50", f"run_dir={tmp_path}", "resume=true"))
    assert trainer.step == step
    assert "a kill interrupted a checkpoint's renames" in caplog.text
    assert (tmp_path / "checkpoint" / MANIFEST).exists()
    trainer.close()


def _truncate(path: Path) -> None:
    os.truncate(path, 100)


def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


CORRUPTIONS = {  # what is done to which file -> what the error says
    "truncated buffer": ("buffer/storage/observation.memmap", _truncate, "has 100 bytes, its manifest says"),
    "flipped byte": ("state.pt", _flip_a_byte, "fails its sha1 check"),
    "missing file": ("buffer/storage/action.memmap", Path.unlink, "is missing"),
    "no manifest": (MANIFEST, Path.unlink, "has no manifest.json"),
    "extra file": ("notes.txt", lambda p: p.write_text("x"), "is not listed in"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_a_corrupt_checkpoint_fails_naming_the_file(name, two_checkpoints, tmp_path):
    file, damage, message = CORRUPTIONS[name]
    shutil.copytree(two_checkpoints[1], tmp_path / "checkpoint")
    damage(tmp_path / "checkpoint" / file)
    named = tmp_path / "checkpoint" / (file if name != "no manifest" else "")
    with pytest.raises(CheckpointError, match=message) as error:
        OnlineTrainer(_compose(*ARGS, "steps=50", f"run_dir={tmp_path}", "resume=true"))
    assert str(named).rstrip("/") in str(error.value)


def test_resume_without_a_checkpoint_fails_naming_the_directory(tmp_path):
    run = tmp_path / "mistyped"
    with pytest.raises(CheckpointError, match="holds no checkpoint") as error:
        OnlineTrainer(_compose(*ARGS, f"run_dir={run}", "resume=true"))
    assert str(run) in str(error.value)
    assert not (run / "eval.csv").exists()


def _files(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_resume_with_other_settings_fails_naming_them_and_changes_nothing(two_checkpoints, tmp_path):
    shutil.copytree(two_checkpoints[1], tmp_path / "checkpoint")
    before = _files(tmp_path)
    with pytest.raises(CheckpointError, match="trained with other settings") as error:
        OnlineTrainer(
            _compose(*ARGS, "steps=60", "agent.lr=0.001", "seed=2", f"run_dir={tmp_path}", "resume=true")
        )
    message = str(error.value)
    assert "agent.lr is 0.0003 in the checkpoint, 0.001 here; seed is 1 in the checkpoint, 2 here." in message
    assert "Pass agent.lr=0.0003 seed=1 to continue the run as it was trained" in message
    assert str(tmp_path) in message
    assert _files(tmp_path) == before  # nothing read into a trainer, nothing cut or rewritten


def test_a_resume_may_change_how_long_and_how_it_reports_and_what_the_agent_never_reads(
    two_checkpoints, tmp_path
):
    shutil.copytree(two_checkpoints[1], tmp_path / "checkpoint")
    trainer = OnlineTrainer(_compose(
        *ARGS, "steps=60", "eval_every=30", "checkpoint_every=0", "logger=none", "num_threads=1",
        "agent.skills.forgetting=0.5", "agent.skills.subspace_dim=null", "agent.state_rotation.hidden=5",
        f"run_dir={tmp_path}", "resume=true",
    ))  # fmt: skip
    assert (trainer.step, trainer.updates) == (50, 50)
    trainer.close()


def test_a_resume_compares_a_setting_the_checkpoint_predates_with_its_default(tmp_path):
    """A state-rotation checkpoint written before ``agent.state_rotation`` existed resumes with the defaults (what
    it was trained with) and refuses another width, naming it, instead of failing to load the weights."""
    import torchrl_sileo.agents.checkpoints as checkpoints

    run = [*ARGS, "agent.dynamics=state_rotation", "task.episode_length=10", "seed_steps=10"]
    OnlineTrainer(_compose(*run, "steps=20", f"run_dir={tmp_path}")).train()
    state_file = tmp_path / "checkpoint" / "state.pt"
    state = torch.load(state_file, weights_only=False)
    assert state["config"]["agent"].pop("state_rotation") == {"generators": 8, "hidden": 64, "terms": 4}
    torch.save(state, state_file)
    (tmp_path / "checkpoint" / MANIFEST).unlink()
    checkpoints._write_manifest(tmp_path / "checkpoint")  # an older trainer's checkpoint, complete and valid
    before = _files(tmp_path)
    with pytest.raises(CheckpointError, match="trained with other settings") as error:
        OnlineTrainer(_compose(*run, "steps=30", "agent.state_rotation.hidden=256", f"run_dir={tmp_path}",
                               "resume=true"))  # fmt: skip
    assert (
        "agent.state_rotation.hidden was 64 (its default: the checkpoint predates the setting), 256 here. "
        "Pass agent.state_rotation.hidden=64 to continue" in str(error.value)
    )
    assert _files(tmp_path) == before
    trainer = OnlineTrainer(_compose(*run, "steps=30", f"run_dir={tmp_path}", "resume=true"))
    assert trainer.step == 20
    trainer.close()


def test_a_checkpoint_records_its_machine_and_a_resume_elsewhere_says_so(tmp_path, caplog):
    """The checkpoint holds the machine it was written on; a resume on a machine described otherwise (another
    CPU, other kernels) continues, and warns naming both, since its results may then differ in the last digits."""
    import torchrl_sileo.agents.checkpoints as checkpoints

    run = [*ARGS, "task.episode_length=10", "seed_steps=10"]
    OnlineTrainer(_compose(*run, "steps=20", f"run_dir={tmp_path}")).train()
    state_file = tmp_path / "checkpoint" / "state.pt"
    state = torch.load(state_file, weights_only=False)
    here = checkpoints.machine()
    assert state["machine"] == here and here["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    with caplog.at_level(logging.WARNING, logger="torchrl_sileo.agents.trainer"):
        OnlineTrainer(_compose(*run, "steps=30", f"run_dir={tmp_path}", "resume=true")).close()
    assert "was written on" not in caplog.text  # the same machine: nothing to say
    state["machine"] = {**here, "cpu": "Other CPU (family 1 model 2)", "cpu_capability": "DEFAULT"}
    torch.save(state, state_file)
    (tmp_path / "checkpoint" / MANIFEST).unlink()
    checkpoints._write_manifest(tmp_path / "checkpoint")
    with caplog.at_level(logging.WARNING, logger="torchrl_sileo.agents.trainer"):
        trainer = OnlineTrainer(_compose(*run, "steps=30", f"run_dir={tmp_path}", "resume=true"))
    assert trainer.step == 20
    trainer.close()
    assert (
        f"written on Other CPU (family 1 model 2), torch {torch.__version__} with DEFAULT kernels"
        in caplog.text
    )
    assert f"this machine is {here['cpu']}" in caplog.text


def test_config_differences_reads_the_settings_a_checkpoint_holds():
    saved = {"seed": 1, "steps": 9, "logger": {"name": "csv"}, "agent": {"lr": 0.1, "skills": {"prior": 2.0}}}
    given = {"seed": 1, "steps": 99, "logger": {"name": "wandb"}, "num_threads": 4,  # run control, newer keys
             "agent": {"lr": 0.1, "horizon": 5, "skills": {"prior": 0.5}}}  # fmt: skip
    assert config_differences(saved, given) == {"agent.skills.prior": (2.0, 0.5)}
    assert config_differences(saved, given, ignore=["agent.skills"]) == {}
    assert config_differences(saved, saved) == {}
    # a setting that the checkpoint predates is compared with its default, where there is one
    defaults = {"agent": {"horizon": 3, "skills": {"prior": 1.0}}, "seed": 0}
    assert config_differences(saved, given, defaults=defaults) == {
        "agent.horizon": (3, 5), "agent.skills.prior": (2.0, 0.5)}  # fmt: skip
    assert config_differences(saved, {**given, "agent": {"lr": 0.1, "horizon": 3}}, defaults=defaults) == {}
    # the SILEO agent reads every setting, but the state rotation's, which only that dynamics reads
    assert unused_settings(AgentConfig(name="sileo", dynamics="state_rotation")) == ()
    assert unused_settings(AgentConfig(name="sileo")) == ("agent.state_rotation",)
    with pytest.raises(ValueError, match="agent.name must be one of"):
        unused_settings(AgentConfig(name="dreamer"))


def test_a_new_run_refuses_a_directory_with_outputs(two_checkpoints, tmp_path):
    shutil.copytree(two_checkpoints[1], tmp_path / "checkpoint")
    with pytest.raises(CheckpointError, match="already holds the outputs of a run") as error:
        OnlineTrainer(_compose(*ARGS, f"run_dir={tmp_path}"))
    assert "resume=true" in str(error.value)


def test_a_finished_run_resumed_does_nothing(two_checkpoints, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="torchrl_sileo.agents.trainer")
    shutil.copytree(two_checkpoints[1], tmp_path / "checkpoint")
    manifest = (tmp_path / "checkpoint" / MANIFEST).read_text()
    trainer = OnlineTrainer(_compose(*ARGS, "steps=50", f"run_dir={tmp_path}", "resume=true"))
    trainer.train()
    assert (trainer.step, trainer.updates, len(trainer.buffer)) == (50, 50, 50)  # not one step more
    assert (tmp_path / "checkpoint" / MANIFEST).read_text() == manifest  # not rewritten
    assert "is complete at agent step 50 (steps=50): nothing to do" in caplog.text


def test_steps_zero_trains_nothing(tmp_path):
    trainer = OnlineTrainer(_compose(*ARGS, "steps=0", "eval_at_start=false", f"run_dir={tmp_path}"))
    trainer.train()
    assert (trainer.step, trainer.updates, len(trainer.buffer)) == (0, 0, 0)
    assert _saved_step(tmp_path) == 0
    assert not (tmp_path / "eval.csv").exists()


def test_the_manifest_lists_every_file_with_its_size_and_sha1(two_checkpoints):
    import hashlib

    folder = two_checkpoints[1]
    files = json.loads((folder / MANIFEST).read_text())["files"]
    on_disk = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} - {MANIFEST}
    assert set(files) == on_disk and "state.pt" in files
    for name, entry in files.items():
        data = (folder / name).read_bytes()
        assert entry == {"bytes": len(data), "sha1": hashlib.sha1(data).hexdigest()}


def test_the_checkpoint_records_the_csv_sizes_and_is_at_an_episode_boundary(tmp_path):
    cfg = _compose(
        *FAST, "steps=40", "eval_every=10", "checkpoint_every=20", "logger=csv", f"run_dir={tmp_path}"
    )
    trainer = OnlineTrainer(cfg)
    saves = []
    save = trainer.save
    trainer.save = lambda: (saves.append((trainer.step, trainer.at_boundary, trainer.replay.pending)), save())
    trainer.train()
    assert [s[:2] for s in saves] == [
        (25, True),
        (40, False),
    ]  # due at 20, written at the first episode's end
    assert saves[0][2] is None  # at an episode boundary nothing is held back
    state = torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)
    assert state["outputs"]["eval.csv"] == (tmp_path / "eval.csv").stat().st_size
    logged = {p.relative_to(tmp_path).as_posix() for p in (tmp_path / "logs").rglob("*.csv")}
    assert logged and logged <= set(state["outputs"])


def test_the_last_checkpoint_mid_episode_holds_the_running_episode_and_a_continued_run_stores_it(tmp_path):
    """Checkpoints come at episode boundaries but for the last of a run: there the running episode's steps
    (held back from the buffer, which receives whole episodes) are part of the checkpoint. Resumed to finish,
    they stay held back; continued, the collector starts new episodes, so the cut one ends there and is stored."""
    args = [*ARGS, f"run_dir={tmp_path}"]
    trainer = OnlineTrainer(_compose(*args, "steps=40"))
    trainer.train()
    trainer.close()
    stored, held = trainer.buffer[:], trainer.replay.pending
    assert (len(stored), held.shape) == (25, (15,))  # the first episode; 15 steps of the second
    state = torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)
    assert (state["transitions"], state["episode_offset"]) == (25, 2)
    _assert_same_buffer(state["pending"], held)
    finished = OnlineTrainer(_compose(*args, "steps=40", "resume=true"))
    assert len(finished.buffer) == 25
    _assert_same_buffer(finished.replay.pending, held)
    finished.close()
    continued = OnlineTrainer(_compose(*args, "steps=60", "resume=true"))
    assert continued.replay.pending is None
    _assert_same_buffer(continued.buffer, torch.cat([stored, held]))
    continued.train()
    continued.close()
    assert (continued.step, len(continued.buffer), continued.replay.pending.shape) == (60, 40, (20,))
    assert continued.replay.pending["episode"].unique().tolist() == [2]  # a new episode, steps 41 to 60
