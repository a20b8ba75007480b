"""The checkpoint layout is pinned to checkpoint.FORMAT: a change of layout without a bump fails here.

A checkpoint of an older layout must be refused with a one-line message ("not an oprl checkpoint of
format N"), not half-loaded into a run (which is what happened when issue 17 flattened DQN's Adam state
and format 1 files failed with a shape error deep in the restore). After a deliberate layout change, bump
FORMAT and rewrite the pinned layout: OPRL_PIN_LAYOUT=1 pytest tests/test_checkpoint.py.
"""

import json
import os
from pathlib import Path

import pytest
from conftest import tiny

from oprl_cli import checkpoint
from oprl_cli.config import ConfigError
from oprl_cli.trainer import train

PINNED = Path(__file__).with_name("checkpoint_layout.json")
RUNS = {
    "dqn-main": {},
    "dqn-oprl": {"scheme.name": "oprl", "scheme.oprl.capacity": 20, "scheme.oprl.retain": 10},
}


class Capture:
    """A checkpointer that keeps the state of its first checkpoint (after a WeightUpdate for OP-RL)."""

    def __init__(self, at: int):
        self.at, self.state = at, None

    def due(self, env_steps: int) -> bool:
        return self.state is None and env_steps >= self.at

    def save(self, state, env_steps: int) -> None:
        self.state = state


def layouts() -> dict:
    found = {}
    for name, overrides in RUNS.items():
        capture = Capture(at=1500)
        train(tiny(total_steps=1600, **{"scheme.oprl.weight_updates": 5, **overrides}), checkpointer=capture)
        found[name] = checkpoint.layout(capture.state)
    return found


def test_checkpoint_layout_is_the_one_its_format_stands_for():
    found = layouts()
    pinned = json.loads(PINNED.read_text()) if PINNED.exists() else {"format": None, "layouts": None}
    if os.environ.get("OPRL_PIN_LAYOUT"):
        assert pinned["format"] != checkpoint.FORMAT or pinned["layouts"] == found, (
            "the layout changed but checkpoint.FORMAT did not: bump it first"
        )
        PINNED.write_text(json.dumps({"format": checkpoint.FORMAT, "layouts": found}, indent=1, sort_keys=True) + "\n")
    pinned = json.loads(PINNED.read_text())
    assert pinned["format"] == checkpoint.FORMAT, "checkpoint.FORMAT changed: rewrite the pinned layout"
    for name in RUNS:
        assert found[name] == pinned["layouts"][name], (
            f"{name}: the checkpoint layout changed: bump checkpoint.FORMAT, then OPRL_PIN_LAYOUT=1 pytest {__file__}"
        )


def test_a_checkpoint_of_another_format_is_refused_with_its_name(tmp_path):
    checkpoint.save(tmp_path, 100, {"learner": {}})
    path = checkpoint.files(tmp_path)[0][1]
    old = checkpoint.torch.load(path, weights_only=False)
    old["format"] = min(checkpoint.READS) - 1
    checkpoint.torch.save(old, path)
    with pytest.raises(ConfigError, match="ckpt-000000000100.pt: not an oprl checkpoint of format 2 or 3"):
        checkpoint.load_latest(tmp_path)


def test_a_resumed_run_is_timed_over_every_segment():
    """perf/mean_sps of a resumed run: its env steps over the wall time of all its segments (format 3's
    clock), not over the last segment alone; a format 2 checkpoint has no clock, so the steps before it
    stay untimed rather than credited to the last segment."""
    cfg = tiny(total_steps=1000)
    capture = Capture(at=600)
    train(cfg, checkpointer=capture)
    state = capture.state
    assert state["timed_steps"] == state["env_steps"] >= 600 and state["wall_seconds"] > 0
    resumed = train(cfg, resume=state)
    assert resumed.env_steps == resumed.timed_steps == 1000
    assert resumed.wall_seconds > state["wall_seconds"]
    assert resumed.mean_sps == resumed.timed_steps / resumed.wall_seconds
    untimed = train(cfg, resume={k: v for k, v in state.items() if k not in ("wall_seconds", "timed_steps")})
    assert untimed.env_steps == 1000 and untimed.timed_steps == 1000 - state["env_steps"]
