"""Every benchmark script and every recipe runs in its quick mode and prints its figure: a script that breaks fails
the suite. Each runs as documented, from the repository root, in a subprocess with a time limit; a quick mode
writes nothing into the repository. And the benchmark runs start or resume as their folder says.

``recipes/demo.py``'s quick mode (``--config-name demo_quick``) is run by tests/test_demo.py, which also checks
its claims. ``benchmarks/bench_*.py`` is globbed, so a new script is run here as soon as it exists (and fails until its figure
line is added to ``FIGURES``). The quick modes that cost the most are marked ``slow``: CI runs them all;
``-m "not slow"`` leaves them out of a local run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
ENV = {
    **os.environ,
    "PYTHONPATH": str(ROOT),
    "OMP_NUM_THREADS": "1",
    "WANDB_MODE": "offline",
    "MUJOCO_GL": "egl",
}
TIMEOUT = 280  # seconds per script, under the suite's 300 s per test
NUMBER = r"-?[0-9.]+(?:e[-+][0-9]+)?"

# The figure line(s) of each benchmark's quick run: its ratio against a baseline measured in the same run.
FIGURES = {
    "bench_action_rotations.py": [rf"^cost 1M block: {NUMBER} ms per plan, {NUMBER}x the MLP$",
                                  rf"^fit latent 16 rotation field block: held-out MSE / no change {NUMBER}$"],
    "bench_clustering.py": [rf"full  : ours {NUMBER} s \(matrix included\), loss ratio {NUMBER}, time ratio {NUMBER}",
                            rf"sample: ours {NUMBER} s, loss ratio {NUMBER}, time ratio {NUMBER}",
                            rf"subset / fasterpam's {NUMBER}"],
    "bench_dynamics_report.py": [rf"^mlp dynamics, agent step \d+: latent MSE / no change at k=1..3( {NUMBER}){{3}}; reward error",
                                 rf"^state_rotation dynamics, agent step \d+: latent MSE / no change at k=1..3( {NUMBER}){{3}}; reward",
                                 rf"^state_rotation generator norm median {NUMBER} max {NUMBER}; Taylor step error max {NUMBER}$",
                                 rf"^mlp probe: observation variance missed {NUMBER}; imagined latent read as observation / no change at k=1..3( {NUMBER}){{3}}$"],
    "bench_dynamics_offline.py": [rf"^mlp, 20 updates: held-out latent MSE / no change at k=1..3( {NUMBER}){{3}}; reward error",
                                  rf"^state_rotation, 20 updates: held-out latent MSE / no change at k=1..3( {NUMBER}){{3}}; "],
    "bench_geometry.py": [rf"^solve .* ratio {NUMBER} \(goal <= 1.3\)", rf"^accumulate .* fraction {NUMBER}",
                          rf"^det .*SO\(224\).* cost ratio {NUMBER}", rf"^pairwise .* speed-up {NUMBER}x",
                          rf"^task .* \(distance {NUMBER} \+- {NUMBER}\)"],
    "bench_latent_agent_model.py": [rf"^\(a\) agent's rotations, as trained: held-out latent error / no change at k=1..5( {NUMBER}){{5}}$",
                                    rf"^\(e\) TD-MPC2's dynamics MLP, executed actions: held-out latent error / no change at k=1..5( {NUMBER}){{5}}$"],
    "bench_latent_agent_reward.py": [rf"^run \| observed state, encoded: reward error / MLP's at k=1..3( {NUMBER}){{3}}$",
                                     rf"^run \| the agent's rotations: reward error / MLP's at k=1..3( {NUMBER}){{3}}$",
                                     rf"^run \| the agent's rotations tuned on the reward through TD-MPC2's head \(3 "
                                     rf"steps\): reward error / MLP's at k=1..3( {NUMBER}){{3}}$"],
    "bench_latent_model.py": [rf"^walker-walk spread seed 1 \| latent, generators: held-out MSE / no change at k=1..5( {NUMBER}){{5}}$",
                              rf"^walker-walk spread seed 1 \| latent, Wahba: held-out MSE / no change at k=1..5( {NUMBER}){{5}}$",
                              rf"^transfer seed 1 \| walk vs run, latent: distance {NUMBER} \+- {NUMBER}"],
    "bench_latent_speed.py": [rf"^\| tiny \| 16 \| 4 \| dense( \| {NUMBER}){{9}} \|$"],
    "bench_model_quality.py": [r"^## walker-walk, random$", r"^## walker-walk, agent \(seed 1\)$",
                               rf"^\| rotation, defaults .* \| \*\*{NUMBER}\*\* \|", rf"^\| MLP .* \| \*\*{NUMBER}\*\* \|"],
    "bench_planner.py": [rf"heads zero: DiscreteMPPIPlanner .* speed-up +{NUMBER}x",
                         rf"heads informative: DiscreteMPPIPlanner .* speed-up +{NUMBER}x"],
    "bench_pruning.py": [rf"^prune \+ RotationWorldModel\(223, 512\): {NUMBER} s \({NUMBER} of the 30 s budget\)",
                         rf"^prune, no world model: {NUMBER} s", rf"max_skills= 64: .* \(x{NUMBER} vs 64 slots\)"],
    "bench_pruner_overhead.py": [rf"^SkillPruner / bare = {NUMBER} \(overhead {NUMBER} %\), best of each$"],
    "bench_replay_sampling.py": [rf"sampled {NUMBER}x as often as uniform when stored every step"],
    "bench_scaling.py": [rf"^\|  24 \|  64 \| .* \| +{NUMBER}x \|$", r"^plot: .*scaling\.png$"],
    "bench_simnorm_sphere.py": [rf"^\| walker-walk spread \| whole vector \(SimplexSphere\) \| {NUMBER} \| {NUMBER} \|$",
                                rf"^\| walker-walk spread \| blocks SO\(8\)\^G \| {NUMBER} \| {NUMBER} \|$"],
    "bench_sphere_scale.py": [rf"^\| planted linear flows, quick \| \*\*scale chosen from data\*\* \| {NUMBER} \| {NUMBER} \| {NUMBER} \|"],
    "bench_skill_planner.py": [rf"^\| pooled \| — \| {NUMBER} ± {NUMBER} \|", r"^\* Returns: the planner scores"],
    "bench_tdmpc2_loop.py": [rf"^walker-walk  1M +1 \| .* {NUMBER}x \| .* {NUMBER}x$",
                             rf"^sileo walker-walk 1M heads informative: .*: {NUMBER}x$",
                             rf"^sileo-latent walker-walk 1M heads informative: .*TdMpc2Planner {NUMBER} \({NUMBER}x\).*: {NUMBER}x$",
                             rf"^sileo-latent-learned-sphere walker-walk 1M heads informative: .*TdMpc2Planner {NUMBER} \({NUMBER}x\).*: {NUMBER}x$",
                             rf"^sileo-latent-subspace16 walker-walk 1M heads informative: .*TdMpc2Planner {NUMBER} \({NUMBER}x\).*: {NUMBER}x$",
                             rf"^rotation dynamics walker-walk 1M: plan CPU s MLP {NUMBER} rotation {NUMBER}: {NUMBER}x; state rotation {NUMBER}: {NUMBER}x; free dynamics .* {NUMBER}: {NUMBER}x$",
                             rf"^loop walker-walk 1M, 1 env, .*: {NUMBER}x$"],
    "bench_transfer.py": [rf"^basis .* speed-up {NUMBER}x", rf"^match .* speed-up {NUMBER}x"],
    "bench_world_model.py": [rf"^predict  walker .* speed-up +{NUMBER}x", rf"^observe  d 28 -> 56: time x{NUMBER}"],
}  # fmt: skip
# The costliest quick runs (CPU seconds on the 2-core CI machine, most of it two or three Python start-ups).
SLOW = {
    "bench_latent_agent_model.py",
    "bench_latent_agent_reward.py",
    "bench_model_quality.py",
    "bench_skill_planner.py",
    "bench_pruning.py",
    "bench_tdmpc2_loop.py",
    "transfer",
}

# Each recipe's quick command (run from the repository root; {out} is the test's temporary folder), its figure
# line and the file it draws.
RECIPES = {
    "train": (["recipes/train.py", "budget=tiny", "progress=false", "logger=csv", "run_dir={out}",
               "hydra.run.dir={out}"], [rf"eval at \d+ env steps: return {NUMBER} \+- {NUMBER}"], "eval.csv"),
    "factoring": (["recipes/factoring.py", "--config-name", "factoring_quick", "hydra.run.dir={out}"],
                  [r"Planted check on walker's primitives", r"^\| planted \| 2 \| 2 \|"], "factoring.png"),
    "transfer": (["recipes/transfer.py", "--config-name", "transfer_quick", "hydra.run.dir={out}"],
                 [rf"^\| walker \(walker-walk vs walker-run\) \| {NUMBER} ± {NUMBER} \| 24 \| {NUMBER} \("],
                 "transfer.png"),
    "plot": (["recipes/plot.py", "curves", "--task", "walker-walk", "ours=benchmarks/fidelity/walker-walk-1M-seed*",
              "--out", "{out}/curves.png"], [r"wrote .*curves\.png"], "curves.png"),
}  # fmt: skip


def _repository_files() -> dict[Path, int]:
    """What a script could write in the repository: every file under ``benchmarks/`` but the scripts (the committed
    figures, reports and runs, and ``benchmarks/.cache/``), with its mtime."""
    return {
        p: p.stat().st_mtime_ns
        for p in (ROOT / "benchmarks").rglob("*")
        if p.is_file() and p.suffix != ".py" and "__pycache__" not in p.parts
    }


def _run(command: list[str], env: dict[str, str] = ENV) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *command], cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT
    )


def _check(result: subprocess.CompletedProcess, figures: list[str]) -> None:
    output = result.stdout + result.stderr  # logging writes to stderr
    assert result.returncode == 0, output[-4000:]
    for figure in figures:
        assert re.search(figure, output, re.M), f"no line matches {figure!r} in:\n{output[-4000:]}"


def _param(name: str):
    return (
        pytest.param(name, marks=pytest.mark.slow, id=name) if name in SLOW else pytest.param(name, id=name)
    )


@pytest.mark.parametrize("script", [_param(p.name) for p in sorted((ROOT / "benchmarks").glob("bench_*.py"))])
def test_benchmark_quick_mode_prints_its_figure(script):
    assert script in FIGURES, f"benchmarks/{script}: add its figure line(s) to FIGURES"
    before = _repository_files()
    _check(_run([f"benchmarks/{script}", "--quick"]), FIGURES[script])
    assert _repository_files() == before  # no committed artefact, nothing under benchmarks/.cache


@pytest.mark.slow
def test_skill_planner_quick_mode_with_latent_rotations():
    """``FIGURES`` runs each script once with ``--quick`` alone: the skill planner's latent path
    (``--dynamics-space latent``: rotations on TD-MPC2's latent, every diagnostic on the latents) runs here."""
    before = _repository_files()
    result = _run(["benchmarks/bench_skill_planner.py", "--quick", "--dynamics-space", "latent"])
    _check(result, [*FIGURES["bench_skill_planner.py"], r"skill rotations on TD-MPC2's latent\)$",
                    rf"^\| 1 \| {NUMBER} / {NUMBER} \| {NUMBER} \({NUMBER}\) \|",
                    r"^No committed observation-space returns .* no comparison\.$"])  # fmt: skip
    assert _repository_files() == before


@pytest.mark.slow
def test_latent_agent_reward_scored_on_a_runs_own_episodes_as_a_test_run_equals_its_default(
    tmp_path, monkeypatch
):
    """``bench_latent_agent_reward.py --test-run-dirs``: a run scored on its own held-out episodes as if they were
    another run's (skills relabelled by its primitives) equals its default report, windows and errors; ``--merge``
    of the two reports holds both columns and counts the runs within 1.25x."""
    monkeypatch.setenv("MUJOCO_GL", "egl")  # the bench restores trainers, with their envs, in this process
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    model = importlib.import_module("bench_latent_agent_model")
    bench = importlib.import_module("bench_latent_agent_reward")
    run = tmp_path / "run"
    _check(_run(["recipes/train.py", *model.QUICK_RUN, f"run_dir={run}", f"hydra.run.dir={run}"]), [])
    common = ["--run-dirs", str(run), "--reward-steps", "0"]
    bench.main([*common, "--out", str(tmp_path / "own.md")])
    bench.main([*common, "--test-run-dirs", str(run), "--out", str(tmp_path / "test.md")])
    (own,), (test,) = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("own", "test"))
    assert test["test_run"] == "run" and test["windows"] == own["windows"] and min(own["windows"]) > 0
    assert test["rows"].keys() == own["rows"].keys()
    for name, row in own["rows"].items():
        for key in ("reward", "latent"):
            assert test["rows"][name][key] == pytest.approx(row[key], rel=1e-4), (name, key)
    bench.main(
        [
            "--merge",
            str(tmp_path / "own.json"),
            str(tmp_path / "test.json"),
            "--out",
            str(tmp_path / "all.md"),
        ]
    )
    lines = (tmp_path / "all.md").read_text().splitlines()
    assert any(
        line.startswith("Command: ") and "--test-run-dirs" in line and "--merge" in line for line in lines
    )
    header = next(line for line in lines if line.startswith("| model |"))
    assert "| run | run on run's episodes | mean | within 1.25x |" in header
    mlp = next(line for line in lines if line.startswith(f"| {bench.MLP} |"))
    assert "| 2 of 2 |" in mlp  # the reference is within 1.25x of itself


def test_fidelity_official_without_the_checkout_says_how_to_get_it():
    env = {k: v for k, v in ENV.items() if k != "TDMPC2_OFFICIAL"}
    result = _run(["benchmarks/fidelity_official.py", "--quick"], env=env)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1] == (
        "fidelity_official.py compares against a checkout of the official TD-MPC2: pass --tdmpc2 PATH or set "
        "TDMPC2_OFFICIAL (git clone https://github.com/nicklashansen/tdmpc2 && git -C tdmpc2 checkout e9f5932)."
    )


@pytest.mark.parametrize("recipe", [_param(name) for name in RECIPES])
def test_recipe_quick_mode_prints_its_figure(recipe, tmp_path):
    command, figures, drawn = RECIPES[recipe]
    before = _repository_files()
    _check(_run([part.format(out=tmp_path) for part in command]), figures)
    assert (tmp_path / drawn).stat().st_size > 0
    assert _repository_files() == before


@pytest.fixture
def skill_planner(monkeypatch, tmp_path):
    """``benchmarks/bench_skill_planner.py`` as a module, its quick runs in ``tmp_path``."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    module = importlib.import_module("bench_skill_planner")
    monkeypatch.setattr(module, "quick_dir", lambda: tmp_path)
    return module


def test_a_benchmark_run_starts_without_a_checkpoint_and_resumes_with_one(
    skill_planner, monkeypatch, tmp_path
):
    commands, steps_written = [], iter([32, 64])  # a run killed at step 32, then one that reached the budget

    def train(command, check, cwd):  # the trainer's part: it leaves a checkpoint at the step it reached
        commands.append(command[1:])
        run_dir = Path(next(c for c in command if c.startswith("run_dir=")).split("=", 1)[1])
        (run_dir / "checkpoint").mkdir(parents=True, exist_ok=True)
        torch.save({"step": next(steps_written)}, run_dir / "checkpoint" / "state.pt")

    monkeypatch.setattr(skill_planner.subprocess, "run", train)
    run_dir = tmp_path / "walker-walk-seed7"
    for _ in range(3):
        assert skill_planner.ensure_run(7, quick=True) == run_dir
    assert skill_planner.QUICK_STEPS == 64
    started, resumed = commands  # the third call found the budget reached: no command
    assert "resume=false" in started and "resume=true" in resumed
    assert [c for c in started if not c.startswith("resume=")] == [
        c for c in resumed if not c.startswith("resume=")
    ]
    assert f"run_dir={run_dir}" in started and "seed=7" in started


def test_a_study_names_its_runs_and_adds_its_overrides(skill_planner, tmp_path):
    study = skill_planner.study_name("latent", 16)
    command = skill_planner.train_command(3, quick=True, space=study)
    assert study == "latent-subspace16"
    assert command[-2] == f"run_dir={tmp_path / 'walker-walk-latent-subspace16-seed3'}"
    assert "agent.dynamics_space=latent" in command and "agent.skills.subspace_dim=16" in command
    whole = skill_planner.train_command(3, quick=True, space="latent")
    assert "agent.dynamics_space=latent" in whole and "agent.skills.subspace_dim=null" in whole
    plain = skill_planner.train_command(3, quick=True)
    assert not any(c.startswith(("agent.dynamics_space", "agent.skills.subspace_dim")) for c in plain)
    assert skill_planner.out_dir(3, study).parts[-2:] == ("latent-subspace16", "seed3")
    trained = skill_planner.study_name("latent", 16, "skill")
    assert trained == "latent-subspace16-terminal-skill"
    assert skill_planner.study_overrides(trained) == [
        "agent.dynamics_space=latent",
        "agent.skills.subspace_dim=16",
        "agent.skills.terminal=skill",
    ]
    assert skill_planner.study_overrides(skill_planner.study_name("observation", terminal="skill")) == [
        "agent.skills.terminal=skill"
    ]
    assert "agent.skills.terminal=state" in command  # pinned: the agent's default depends on the space
    assert (
        skill_planner.default_terminal("latent") == "skill"
        and skill_planner.default_terminal("observation") == "state"
    )
    learned = skill_planner.study_name("latent", terminal="skill", learned_sphere=True)
    assert learned == "latent-learned-sphere-terminal-skill"
    assert skill_planner.study_overrides(learned) == [
        "agent.dynamics_space=latent",
        "agent.skills.latent_learner=learned_sphere",
        "agent.skills.terminal=skill",
    ]
    assert skill_planner.train_command(3, quick=True, space=learned)[-2] == (
        f"run_dir={tmp_path / 'walker-walk-latent-learned-sphere-terminal-skill-seed3'}"
    )
    with pytest.raises(ValueError, match="subspace_dim and learned_sphere need space='latent'"):
        skill_planner.study_name("observation", 16)
    with pytest.raises(ValueError, match="learned_sphere rotations share no subspace"):
        skill_planner.study_name("latent", 16, learned_sphere=True)
    with pytest.raises(ValueError, match="terminal must be one of"):
        skill_planner.study_name("latent", 16, "value")
    with pytest.raises(ValueError, match="space must be one of"):
        skill_planner.train_command(3, quick=True, space="sphere")


def test_committed_studies_are_compared_episode_by_episode(skill_planner, monkeypatch, tmp_path):
    """``--compare-committed``: planted returns of both studies, the paired counts and the sign test known."""
    monkeypatch.setattr(skill_planner, "OUT", tmp_path)
    space = skill_planner.study_name("latent", 16, "skill")
    policies = ("planner", "uniform skills", "random actions")
    planted = {  # seed -> study -> per-episode returns of each policy
        1: {space: ([3.0, 5.0, 1.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]),
            "observation": ([2.0, 5.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0])},
        2: {space: ([4.0, 4.0], [5.0, 5.0], [1.0, 1.0]), "observation": ([3.0, 6.0], [5.0, 5.0], [1.0, 1.0])},
    }  # fmt: skip
    for seed, studies in planted.items():
        for study, returns in studies.items():
            folder = skill_planner.out_dir(seed, study)
            folder.mkdir(parents=True)
            rows = ["episode," + ",".join(policies)]
            rows += [",".join([str(i), *(f"{r[i]:.2f}" for r in returns)]) for i in range(len(returns[0]))]
            (folder / "returns.csv").write_text("\n".join(rows) + "\n")
    text = skill_planner.comparison_report(
        [1, 2], space, "python benchmarks/bench_skill_planner.py --compare"
    )
    assert "Command: `python benchmarks/bench_skill_planner.py --compare`." in text
    # seed 1: wins 3 > 2 and 1 > 0, ties 5 = 5; seed 2: 4 > 3 wins, 4 < 6 loses; pooled 3 wins, 1 loss
    assert "| 1 | 3.0 ± 2.0 | 2.3 ± 2.5 |" in text and "| 2 / 3 (p = 0.50) |" in text
    assert "| 1 / 2 (p = 1.00) |" in text and "| pooled |" in text and "| 3 / 5 (p = 0.62) |" in text
    assert "agree episode by episode" in text  # the same random-action returns: the same episodes
    assert "over 5 episodes, the goal's share of 24 in 30 is 4" in text
    with pytest.raises(ValueError, match=r"no committed returns of the study .* for seeds \[3\]"):
        skill_planner.comparison_report([1, 3], space, "")
    with pytest.raises(ValueError, match="pass --dynamics-space latent"):
        skill_planner.comparison_report([1], "observation", "")


def test_latent_model_command_names_its_settings_and_out_folder(monkeypatch, tmp_path):
    """The report's command: ``--rho`` only when it is not TD-MPC2's 0.5, ``--out`` relative to the repository
    inside it and as given outside it (a folder outside used to fail after the runs)."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    module = importlib.import_module("bench_latent_model")
    inside = ROOT / "benchmarks" / "latent_model_variants" / "walker"
    args = argparse.Namespace(tasks=["walker-walk"], regimes=["spread"], seeds=[1, 2], transfer_seeds=[],
                              steps=2000, horizon=5, sphere_dim=64, hidden=512, rho=0.8,
                              learners=["generators", "wahba"], reencode=False, lr_schedule="constant",
                              linear_path=False, input_noise=0.0, consistency_coef=1.0, train_episodes=10,
                              out=inside)  # fmt: skip
    assert module.command_line(args) == (
        "python benchmarks/bench_latent_model.py --tasks walker-walk --regimes spread --seeds 1 2 --transfer-seeds "
        "--steps 2000 --horizon 5 --sphere-dim 64 --hidden 512 --rho 0.8 --out benchmarks/latent_model_variants/walker"
    )
    args.rho, args.out = 0.5, tmp_path / "elsewhere"
    assert module.command_line(args).endswith(f"--hidden 512 --out {tmp_path / 'elsewhere'}")
    args.learners = ["generators"]  # named only when not both
    assert module.command_line(args).endswith(
        f"--hidden 512 --learners generators --out {tmp_path / 'elsewhere'}"
    )
    args.reencode = True  # a flag, named only when set
    assert module.command_line(args).endswith(
        f"--hidden 512 --learners generators --reencode --out {tmp_path / 'elsewhere'}"
    )
    args.lr_schedule = "cosine"  # named only when not constant
    assert module.command_line(args).endswith(
        f"--reencode --lr-schedule cosine --out {tmp_path / 'elsewhere'}"
    )
    args.linear_path, args.input_noise, args.consistency_coef = True, 0.2, 0.1  # named only when set
    assert module.command_line(args).endswith(
        "--lr-schedule cosine --linear-path --input-noise 0.2 --consistency-coef 0.1 "
        f"--out {tmp_path / 'elsewhere'}"
    )
    args.train_episodes = 20  # named only when not the 10 of the published data
    assert module.command_line(args).endswith(
        "--hidden 512 --train-episodes 20 --learners generators --reencode --lr-schedule cosine --linear-path "
        f"--input-noise 0.2 --consistency-coef 0.1 --out {tmp_path / 'elsewhere'}"
    )


def test_latent_model_report_states_the_load_of_its_runs(monkeypatch):
    """A report gives the load recorded at the end of each prediction run, not the load while it is written
    (a report that merges stored runs would call a busy run quiet), and says which runs recorded none."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    module = importlib.import_module("bench_latent_model")
    monkeypatch.setattr(module.os, "getloadavg", lambda: (0.1, 0.1, 0.1))  # the load now: quiet
    monkeypatch.setattr(module.torch, "get_num_threads", lambda: 1)
    line = module.run_machine([{"load": 2.1}, {"load": 1.8}])
    assert line.endswith(
        "1 torch thread, load average 1.80-2.10 at the end of the runs (busy: other processes ran alongside)"
    )
    line = module.run_machine([{"load": 0.9}, {}, {}])
    assert line.endswith(
        "load average 0.90-0.90 at the end of the runs (quiet); the load of 2 of the 3 runs was not recorded"
    )
    assert module.run_machine([{}]).endswith("1 torch thread; the load of 1 of the 1 runs was not recorded")
    assert module.run_machine([]).endswith("load average 0.10 at the end (quiet)")  # no runs: the load now


def test_reports_name_the_cpu_cores_torch_and_threads(monkeypatch):
    """Every report's machine line names the CPU as a checkpoint records it, the cores, the torch version and the
    torch threads of the run, in the singular for one."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    module = importlib.import_module("_machine")
    cpu = module.machine_description()["cpu"]
    for threads, word in ((1, "1 torch thread"), (3, "3 torch threads")):
        monkeypatch.setattr(module.torch, "get_num_threads", lambda n=threads: n)
        assert module.hardware() == f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {word}"
    monkeypatch.setattr(module.os, "getloadavg", lambda: (2.0, 0.0, 0.0))
    assert module.machine().endswith("load average 2.00 at the end (busy: other processes ran alongside)")


def test_latent_model_rows_do_not_depend_on_what_ran_before(monkeypatch, tmp_path):
    """Every model of a (task, regime, seed) draws its weights from the seed alone: the same numbers whatever
    the global random state left by the runs before it in the process (a merged report mixes such runs)."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    module = importlib.import_module("bench_latent_model")
    args = argparse.Namespace(steps=4, horizon=5, sphere_dim=8, hidden=16, lr=1e-3, rho=0.5, reencode=False,
                              lr_schedule="constant", linear_path=False, input_noise=0.0, consistency_coef=1.0,
                              episodes=3, train_episodes=1, episode_steps=20,
                              learners=["generators", "wahba"])  # fmt: skip

    def rows(state: int) -> dict:
        torch.manual_seed(state)
        torch.rand(state)  # another history before the run
        out = module.evaluate("walker-walk", "spread", 1, args, tmp_path)["rows"]
        return {name: {k: v for k, v in row.items() if k != "seconds"} for name, row in out.items()}

    first, second = rows(0), rows(5)
    assert set(first) >= {"MLP 2x512, one-hot skill", "latent, generators", "latent, Wahba"}
    assert first == second
