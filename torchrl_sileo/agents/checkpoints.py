"""The train recipe's checkpoint files: writing, finding and verifying ``<run_dir>/checkpoint``, the csv outputs
a resume cuts back, and the process's random states.

A checkpoint is a folder: ``state.pt`` (what :class:`~torchrl_sileo.agents.trainer.OnlineTrainer` saves),
``buffer/`` (the replay buffer's ``dumps``, absent while it holds nothing) and ``manifest.json`` (size and sha1
of every other file, written last). It is written as ``checkpoint.tmp``, then renamed into place, so a kill at
any moment leaves a complete checkpoint (``checkpoint``, or after a kill between the two renames
``checkpoint.tmp``/``checkpoint.old``); it is read only after every file passed its manifest.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
    >>> run_dir = Path(tempfile.mkdtemp())
    >>> buffer = ReplayBuffer(storage=LazyTensorStorage(10))
    >>> _ = buffer.extend(TensorDict({"x": torch.arange(3)}, [3]))
    >>> path = write_checkpoint(run_dir, {"step": 3, "config": {"num_envs": 1, "steps": 3}}, buffer)
    >>> sorted(p.name for p in path.iterdir()), has_checkpoint(run_dir)
    (['buffer', 'manifest.json', 'state.pt'], True)
    >>> read_checkpoint(run_dir, {"num_envs": 1, "steps": 10})["step"]  # a run may be resumed for longer
    3
    >>> read_checkpoint(run_dir, {"num_envs": 2, "steps": 10})
    Traceback (most recent call last):
    ...
    torchrl_sileo.agents.checkpoints.CheckpointError: ... was trained with other settings: num_envs is 1 in the checkpoint, 2 here. Pass num_envs=1 to continue the run as it was trained, ...
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.data import ReplayBuffer

from torchrl_sileo.config import AgentConfig, LoggerConfig, ModelConfig, TaskConfig, TrainConfig, config_dict

__all__ = [
    "MANIFEST",
    "RUN_CONTROL",
    "CheckpointError",
    "config_differences",
    "csv_sizes",
    "find_checkpoint",
    "has_checkpoint",
    "machine",
    "read_checkpoint",
    "refuse_prior_outputs",
    "rng_state",
    "resume_config",
    "seed_everything",
    "set_rng_state",
    "trim_outputs",
    "write_checkpoint",
]

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"  # written last into a checkpoint: the size and sha1 of every other file


class CheckpointError(ValueError):
    """A run directory's checkpoint is missing, incomplete, corrupt or does not fit the config."""


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a checkpoint of the train recipe, complete or not (then ``resume=true``)."""
    return any((Path(run_dir) / name).is_dir() for name in ("checkpoint", "checkpoint.tmp", "checkpoint.old"))


def find_checkpoint(run_dir: str | Path) -> Path | None:
    """The run's checkpoint folder, verified against its manifest; ``None`` if ``run_dir`` holds none.

    ``checkpoint/`` is used when it exists (a ``checkpoint.tmp`` beside it is an interrupted write). Without it,
    a kill came between the two renames of :func:`write_checkpoint`: the complete ``checkpoint.tmp`` (the
    newer), else ``checkpoint.old``, is verified and renamed ``checkpoint/``.

    Raises:
        CheckpointError: if the checkpoint used is incomplete or corrupt (naming the file).
    """
    run_dir = Path(run_dir)
    current, tmp, old = (run_dir / name for name in ("checkpoint", "checkpoint.tmp", "checkpoint.old"))
    if current.is_dir():
        _verify(current)
        return current
    for candidate in (tmp, old):
        if candidate.is_dir() and (candidate / MANIFEST).exists():
            _verify(candidate)
            log.warning(
                "%s is missing (a kill interrupted a checkpoint's renames): using %s", current, candidate
            )
            candidate.rename(current)
            return current
    if old.is_dir() or tmp.is_dir():
        raise CheckpointError(
            f"{run_dir} holds only incomplete checkpoints (no {MANIFEST} in {tmp} or {old})."
        )
    return None


def write_checkpoint(run_dir: Path, state: dict, buffer: ReplayBuffer) -> Path:
    """Write ``state`` (``state.pt``) and ``buffer`` as ``<run_dir>/checkpoint``; returns that folder.

    A new folder, ``checkpoint.tmp``, completed by its manifest, replaces the old checkpoint.
    """
    tmp = run_dir / "checkpoint.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    if len(buffer):  # torchrl cannot dump a buffer that holds nothing yet (steps=0)
        buffer.dumps(tmp / "buffer")
    torch.save(state, tmp / "state.pt")
    _write_manifest(tmp)
    current, old = run_dir / "checkpoint", run_dir / "checkpoint.old"
    if current.exists():
        shutil.rmtree(old, ignore_errors=True)  # left by a kill before the last clean-up
        current.rename(old)
    tmp.rename(current)
    shutil.rmtree(old, ignore_errors=True)
    return current


#: The top-level settings that a resumed run may change, those of how long it runs, where it runs and how it
#: reports, not of what it learns; with other ``eval_episodes`` the evaluation envs start again from their seed.
RUN_CONTROL = frozenset({
    "steps", "resume", "run_dir", "progress", "num_threads", "device", "checkpoint_every", "logger", "eval_every",
    "eval_at_start", "eval_episodes", "eval_video",
})  # fmt: skip


def config_differences(
    saved: dict, config: dict, ignore: Iterable[str] = (), defaults: dict | None = None
) -> dict[str, tuple[Any, Any]]:
    """The settings, by dotted name, whose value in ``config`` differs from the checkpoint's ``saved`` config:
    ``{name: (saved value, value in config)}``.

    :data:`RUN_CONTROL` and the names in ``ignore`` (with everything under them, as ``"agent.skills"``) are left
    out. A setting that ``saved`` does not hold (added to the config after the checkpoint was written) was trained
    with the behaviour its default stands for: it is compared with its value in ``defaults``, and left out when
    ``defaults`` does not hold it either.

    Examples:
        >>> saved = {"seed": 1, "steps": 100, "agent": {"lr": 3e-4, "skills": {"forgetting": 1.0}}}
        >>> config_differences(saved, {"seed": 1, "steps": 500, "agent": {"lr": 1e-3, "skills": {"forgetting": None}}})
        {'agent.lr': (0.0003, 0.001), 'agent.skills.forgetting': (1.0, None)}
        >>> config_differences(saved, {"seed": 1, "agent": {"lr": 3e-4, "skills": {}}}, ignore=["agent.skills"])
        {}
        >>> config_differences(saved, {"seed": 1, "agent": {"lr": 3e-4, "width": 256}}, defaults={"agent": {"width": 64}})
        {'agent.width': (64, 256)}
    """
    ignored = tuple(ignore)
    out: dict[str, tuple[Any, Any]] = {}

    def walk(old: Any, new: Any, default: Any, name: str) -> None:
        if name in RUN_CONTROL or any(name == i or name.startswith(f"{i}.") for i in ignored):
            return
        if isinstance(old, dict) and isinstance(new, dict):
            default = default if isinstance(default, dict) else {}
            for key in new:
                if key in old or key in default:
                    value = old[key] if key in old else default[key]
                    walk(value, new[key], default.get(key), f"{name}.{key}" if name else str(key))
        elif old != new:
            out[name] = (old, new)

    walk(saved, config, defaults or {}, "")
    return out


def _defaults() -> dict:
    """Every setting's default, as :func:`~torchrl_sileo.config.config_dict` writes a config (``"???"`` for the
    task's name, which has none): what :func:`read_checkpoint` compares a setting with when a checkpoint predates
    it."""
    return config_dict(
        TrainConfig(task=TaskConfig(), agent=AgentConfig(), model=ModelConfig(), logger=LoggerConfig())
    )


def _hydra_value(value: Any) -> str:
    """``value`` as hydra's command line writes it (``null``, ``true``, ``[1,2]``)."""
    if isinstance(value, (list, tuple)):
        return f"[{','.join(map(_hydra_value, value))}]"
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def read_checkpoint(run_dir: Path, config: TrainConfig | dict, ignore: Iterable[str] = ()) -> dict:
    """The verified ``state.pt`` of the run's checkpoint, checked against the ``config`` that resumes it.

    A resumed run must be the run that was trained: every setting but :data:`RUN_CONTROL` and ``ignore`` (the
    settings the agent does not read, see :func:`~torchrl_sileo.agents.registry.unused_settings`) must equal the
    checkpoint's. A default that changed since the checkpoint was written is caught here, and so is a setting
    added since, given a value other than its default; the error gives the overrides that continue the run as it
    was.

    Raises:
        CheckpointError: if ``run_dir`` holds none, a corrupt one, or one written with other settings.
    """
    path = find_checkpoint(run_dir)
    if path is None:
        raise CheckpointError(
            f"resume=true, but run_dir {run_dir} holds no checkpoint (no checkpoint/ folder): check the "
            "path, or pass resume=false to start a new run there."
        )
    state = torch.load(path / "state.pt", weights_only=False)
    if not isinstance(config, dict):
        config = config_dict(config)
    differences = config_differences(state["config"], config, ignore, defaults=_defaults())
    if differences:
        # the differences in the settings that the checkpoint holds; the others it predates
        held = config_differences(state["config"], config, ignore)
        found = "; ".join(
            f"{name} is {old!r} in the checkpoint, {new!r} here"
            if name in held
            else f"{name} was {old!r} (its default: the checkpoint predates the setting), {new!r} here"
            for name, (old, new) in differences.items()
        )
        overrides = " ".join(f"{name}={_hydra_value(old)}" for name, (old, _) in differences.items())
        raise CheckpointError(
            f"run_dir {run_dir} holds a run that was trained with other settings: {found}. Pass {overrides} to "
            "continue the run as it was trained, or start a new run in another run_dir. A resumed run may change "
            f"only {', '.join(sorted(RUN_CONTROL))}."
        )
    return state


def resume_config(run_dir: str | Path, **overrides) -> TrainConfig:
    """The config saved in the run's checkpoint with ``overrides`` (top-level fields), ``run_dir`` and
    ``resume=True``: the config that resumes the run. The weights are not read.

    Raises:
        CheckpointError: if ``run_dir`` holds no checkpoint, or a corrupt one.
    """
    path = find_checkpoint(run_dir)
    if path is None:
        raise CheckpointError(f"run_dir must hold a checkpoint of the train recipe, found none in {run_dir}")
    saved = torch.load(path / "state.pt", weights_only=False, mmap=True)["config"]
    resume = {**overrides, "run_dir": str(run_dir), "resume": True}
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), saved, resume))


def _write_manifest(folder: Path) -> None:
    files = {
        path.relative_to(folder).as_posix(): {"bytes": path.stat().st_size, "sha1": _sha1(path)}
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }
    tmp = folder / f"{MANIFEST}.part"
    tmp.write_text(json.dumps({"files": files}, indent=1))
    os.replace(tmp, folder / MANIFEST)


def _verify(folder: Path) -> None:
    """Check every file of a checkpoint against its manifest (size, then sha1); raise naming the first bad one."""
    manifest = folder / MANIFEST
    if not manifest.exists():
        raise CheckpointError(
            f"{folder} has no {MANIFEST}: it was not completely written (or comes from an older version of the "
            "trainer), so it cannot be verified."
        )
    try:
        files = json.loads(manifest.read_text())["files"]
    except (json.JSONDecodeError, KeyError) as err:
        raise CheckpointError(f"{manifest} is corrupt: {err}.") from err
    present = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} - {MANIFEST}
    extra = sorted(present - set(files))
    if extra:
        raise CheckpointError(
            f"{folder / extra[0]} is not listed in {manifest}: the checkpoint was modified."
        )
    for name, expected in files.items():
        path = folder / name
        if not path.is_file():
            raise CheckpointError(f"checkpoint file {path} is missing.")
        size = path.stat().st_size
        if size != expected["bytes"]:
            raise CheckpointError(
                f"checkpoint file {path} has {size} bytes, its manifest says {expected['bytes']}: it is truncated "
                "or was modified."
            )
        if _sha1(path) != expected["sha1"]:
            raise CheckpointError(f"checkpoint file {path} fails its sha1 check: it is corrupt.")


def _sha1(path: Path) -> str:
    digest = hashlib.sha1()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# --- the csv outputs ----------------------------------------------------------------------------------------
def _csv_outputs(run_dir: Path) -> list[str]:
    """The csv files the trainer writes under ``run_dir`` (relative paths): eval, skills and csv-logger files."""
    names = [name for name in ("eval.csv", "skills.csv") if (run_dir / name).is_file()]
    return names + sorted(p.relative_to(run_dir).as_posix() for p in (run_dir / "logs").rglob("*.csv"))


def csv_sizes(run_dir: Path) -> dict[str, int]:
    """The byte size of each csv output under ``run_dir``, by relative path (what a checkpoint records)."""
    return {name: (run_dir / name).stat().st_size for name in _csv_outputs(run_dir)}


def trim_outputs(run_dir: Path, sizes: dict[str, int]) -> None:
    """Cut each csv output back to its size at the checkpoint; remove those created after it."""
    for name in _csv_outputs(run_dir):
        path, size = run_dir / name, sizes.get(name)
        if size is None:
            path.unlink()
            log.info("removed %s: written after the checkpoint", path)
        elif path.stat().st_size > size:
            os.truncate(path, size)
            log.info("cut %s to its %d bytes at the checkpoint", path, size)
        elif path.stat().st_size < size:
            log.warning("%s is shorter than at the checkpoint (%d bytes): rows are missing", path, size)
    for name in sorted(set(sizes) - set(_csv_outputs(run_dir))):
        log.warning("%s is missing (%d bytes at the checkpoint): new rows start a new file", run_dir / name,
                    sizes[name])  # fmt: skip


def refuse_prior_outputs(run_dir: Path) -> None:
    """Raise :class:`CheckpointError` if ``run_dir`` already holds a run's checkpoint or csv outputs."""
    names = [n for n in ("checkpoint", "checkpoint.tmp", "checkpoint.old") if (run_dir / n).exists()]
    names += _csv_outputs(run_dir)
    if names:
        raise CheckpointError(
            f"run_dir {run_dir} already holds the outputs of a run ({', '.join(names[:4])}): pass resume=true to "
            "continue it, or choose an empty run_dir."
        )


# --- the machine ------------------------------------------------------------------------------------------
def machine() -> dict[str, str]:
    """What a run's floating-point results depend on beyond its code and config: the CPU (``/proc/cpuinfo``'s
    model name, vendor, family, model and stepping, where it exists), the instruction set torch's CPU kernels
    dispatch to (``torch.backends.cpu.get_cpu_capability()``) and the torch version.

    A run resumes to the digit on a machine with the same description. On another, the kernels may round
    differently, and training amplifies the difference: the continued run is a valid run, but not the one that
    an uninterrupted run would have been.

    Examples:
        >>> sorted(machine())
        ['cpu', 'cpu_capability', 'torch']
        >>> machine()["torch"] == torch.__version__
        True
    """
    fields = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "vendor_id", "cpu family", "model", "stepping") and key not in fields:
                fields[key] = value.strip()
            elif not line.strip() and fields:
                break  # the first processor's block
    except OSError:
        pass
    cpu = fields.get("model name", "unknown CPU")
    if "cpu family" in fields:
        cpu += f" ({fields.get('vendor_id', '?')} family {fields['cpu family']} model {fields.get('model', '?')} "
        cpu += f"stepping {fields.get('stepping', '?')})"
    return {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__}


# --- random states ------------------------------------------------------------------------------------------
def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """The global random states (torch, CUDA when initialised, numpy, python), for :func:`set_rng_state`."""
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
    return {
        "torch": torch.get_rng_state(),
        "cuda": cuda,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restore the global random states saved by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None:
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
