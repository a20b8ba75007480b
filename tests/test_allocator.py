"""allocator.py: a training process reuses freed tensor memory instead of faulting fresh pages in."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys

import pytest

_CHILD = """
import json, resource, sys, numpy as np, torch
from gymnasium import spaces
from torch.nn import functional as F
from oprl_cli.allocator import keep_freed_memory
from oprl_cli.learners.batched import BatchedQ
from oprl_cli.learners.networks import QNetwork
torch.set_num_threads(1)
fixed = keep_freed_memory() if sys.argv[1] == "fixed" else False
P, N = 38, 64  # the delivery Q-network's update for a sweep's population (batch 64)
q = BatchedQ([QNetwork(spaces.Box(0, 20, (4,), np.float32), 4, [100, 50]) for _ in range(P)])
obs, act, target = torch.rand(P, N, 4) * 20, torch.randint(0, 4, (P, N, 1)), torch.randn(P, N)
def update():
    q.zero_grad()
    F.smooth_l1_loss(q(obs).gather(2, act).squeeze(2), target, reduction="none").mean(1).sum().backward()
for _ in range(10):
    update()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    update()
print(json.dumps({"fixed": fixed, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _faults(mode: str) -> dict[str, int]:
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], check=True, capture_output=True, text=True).stdout
    result: dict[str, int] = json.loads(out.strip().splitlines()[-1])
    return result


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_tensors_come_back_from_the_heap_without_page_faults():
    # glibc's default moves its mmap and trim thresholds as the process frees memory, so how many pages a
    # default process faults depends on its history: 6,000-21,000 over the 50 updates in most processes
    # measured here, ~700 in about one in sixteen. The medians of three processes of each kind are compared.
    runs = {mode: [_faults(mode) for _ in range(3)] for mode in ("default", "fixed")}
    assert all(r["fixed"] for r in runs["fixed"]), "keep_freed_memory() did not take on this glibc"
    default, fixed = (statistics.median(r["faults"] for r in runs[mode]) for mode in ("default", "fixed"))
    # default: each update's activations and gradients come back as fresh pages (~100-400 faults an
    # update, 50 updates); fixed: the heap's pages again (a few faults an update). How many pages a fault
    # brings depends on glibc and the kernel: the two kinds of process are compared with each other.
    assert fixed * 5 < default, runs


def test_a_population_process_fixes_the_allocator():
    code = (
        "import dataclasses, json; from oprl_cli import allocator; from oprl_cli.experiments import expand;"
        "from oprl_cli.assemble import build_population;"
        "c = [dataclasses.replace(c, total_steps=10) for _, c in expand('delivery', 'quick')][:2];"
        "build_population(c); print(json.dumps(allocator._done))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert json.loads(out.strip().splitlines()[-1]) is sys.platform.startswith("linux")


_TRAIN = """
import dataclasses, hashlib, sys, torch
import oprl_cli.trainer as trainer
from oprl_cli.experiments import expand
if sys.argv[1] == "default":
    trainer.keep_freed_memory = lambda: False  # glibc's own thresholds
children = [c for _, c in expand("delivery", "quick")][:2]
specs = [trainer.MemberSpec(dataclasses.replace(c, total_steps=1_500, eval_episodes=1)) for c in children]
digest = hashlib.sha256()
for result in trainer.train_population(specs):
    for key, value in sorted(result.policy_state().items()):
        digest.update(key.encode() + value.numpy().tobytes())
    digest.update(repr(sorted(result.evaluation.metrics.items())).encode())
print(digest.hexdigest())
"""


def test_the_allocator_setting_changes_no_number_of_a_training_run():
    """Where tensors live is all it changes: the same population trained with glibc's default thresholds
    and with the fixed ones ends with the same bytes in every member's network and evaluation."""

    def digest(mode: str) -> str:
        cmd = [sys.executable, "-c", _TRAIN, mode]
        return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]

    assert digest("default") == digest("fixed")
