"""The machine line of the benchmark reports (imported as ``from _machine import machine``: scripts run from here).

A figure is read with the machine that measured it: the CPU model (``checkpoints.machine``'s, with its family,
model and stepping), the cores, the torch version and the torch threads, then how busy the cores were.
"""

from __future__ import annotations

import os

import torch

from torchrl_sileo.agents.checkpoints import machine as machine_description


def hardware() -> str:
    """The CPU model, cores, torch version and torch thread count of this machine.

    Examples:
        >>> f"{torch.get_num_threads()} torch thread" in hardware()
        True
    """
    threads = torch.get_num_threads()
    return (
        f"{machine_description()['cpu']}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{threads} torch thread{'s' * (threads != 1)}"
    )


def busy(load: float) -> str:
    """Whether a 1-minute load average says that other processes ran beside a benchmark, which holds about one
    core itself."""
    return "busy: other processes ran alongside" if load > 1.5 else "quiet"


def machine() -> str:
    """:func:`hardware` and the 1-minute load average now, at a report's end."""
    load = os.getloadavg()[0]
    return f"{hardware()}, load average {load:.2f} at the end ({busy(load)})"
