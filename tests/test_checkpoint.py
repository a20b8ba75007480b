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
    old["format"] = checkpoint.FORMAT - 1
    checkpoint.torch.save(old, path)
    with pytest.raises(
        ConfigError, match=f"ckpt-000000000100.pt: not an oprl checkpoint of format {checkpoint.FORMAT}"
    ):
        checkpoint.load_latest(tmp_path)
