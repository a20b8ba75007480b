"""The CLI end to end on tiny budgets, asserting what the MLflow store holds afterwards."""

import re
import tomllib
from pathlib import Path

import pandas as pd
import pytest
import tomli_w
from conftest import EXPERIMENTS, TINY_GAME, oprl_cli
from mlflow.tracking import MlflowClient
from typer.testing import CliRunner

from oprl_cli.cli import app
from oprl_cli.config import parse_set

ANSI = re.compile(r"\x1b\[[0-9;]*m")
TINY_SETS = [f"{k}={v}".replace(" ", "") for k, v in TINY_GAME.items()] + [
    "total_steps=2500",
    "dqn.learning_starts=200",
    "log_interval=500",
    "scheme.oprl.capacity=20",
    "scheme.oprl.retain=10",
    "scheme.oprl.weight_updates=20",
]


def train_args(store, *extra):
    args = ["train", "--tracking-uri", store, "--experiments", str(EXPERIMENTS), *extra]
    for item in TINY_SETS:
        args += ["--set", item]
    return args


def runs(store):
    client = MlflowClient(store)
    exp = client.get_experiment_by_name("oprl-delivery")
    return client, ([] if exp is None else client.search_runs([exp.experiment_id]))


def test_help_lists_commands():
    result = CliRunner().invoke(app, ["--help"])
    text = ANSI.sub("", result.output)
    assert result.exit_code == 0 and "train" in text and "eval" in text


@pytest.mark.parametrize(
    ("command", "shown"),
    [
        (
            ["train"],
            ["<main|fixed|dynamic|oprl>", "<eq10|eq11|eq12>", "[default: main]", "[default: quick]", "Examples:"],
        ),
        (["compare"], ["<baselines|ablation>", "<local|ray>", "[default: 64]", "[default: delivery]", "Examples:"]),
        (["table"], ["<markdown|csv|latex>", "[default: markdown]", "--archive", "Examples:"]),
        (["export"], ["[default: quick]", "Example:"]),
    ],
)
def test_help_lists_choices_defaults_and_an_example(command, shown):
    result = CliRunner().invoke(app, [*command, "--help"], env={"COLUMNS": "200"})
    text = " ".join(ANSI.sub("", result.output).replace("│", " ").split())
    assert result.exit_code == 0
    for needle in shown:
        assert needle in text, (needle, text)


def test_train_oprl_records_everything_in_mlflow(store):
    result = CliRunner().invoke(app, train_args(store, "--scheme", "oprl", "--seed", "1"))
    assert result.exit_code == 0, result.output
    assert f"mlflow ui --backend-store-uri {store}" in result.output
    client = MlflowClient(store)
    exp = client.get_experiment_by_name("oprl-delivery")
    link = f"http://127.0.0.1:5000/#/experiments/{exp.experiment_id}/runs?workflowType=machine_learning"
    assert link in " ".join(result.output.split())  # the runs view, not MLflow 3's GenAI pages
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    assert (
        "charging & delivery" in exp.tags["mlflow.note.content"]
        and "oprl table --env delivery" in exp.tags["mlflow.note.content"]
    )
    # not a terminal: plain progress lines (at most one per tenth of the budget), the last at 100%
    lines = [line for line in result.output.splitlines() if line.startswith("delivery__oprl__M20-K10__s1: ")]
    assert 1 <= len(lines) <= 10 and "2,500/2,500 env steps (100%)" in lines[-1], result.output
    assert all("env steps/s" in line and "deliveries" in line for line in lines)
    client, found = runs(store)
    assert len(found) == 1
    run = found[0]
    assert run.info.status == "FINISHED"
    assert run.info.run_name == "delivery__oprl__M20-K10__s1"
    tags = run.data.tags
    assert tags["env"] == "delivery" and tags["scheme"] == "oprl" and tags["seed"] == "1"
    assert tags["setting"] == "M20-K10" and len(tags["config_hash"]) == 16 and "git_commit" in tags
    params = run.data.params
    assert params["scheme.oprl.capacity"] == "20" and params["gamma"] == "0.95" and params["total_steps"] == "2500"
    metrics = run.data.metrics
    for key in (
        "rollout/deliveries",
        "rollout/charges",
        "rollout/ep_len",
        "rollout/balanced_return",
        "train/loss",
        "rollout/epsilon",
        "perf/sps",
        "balancer/loss",
        "balancer/pair_accuracy",
        "eval/deliveries",
        "eval/charges",
    ):
        assert key in metrics, key
    history = client.get_metric_history(run.info.run_id, "rollout/deliveries")
    steps = [m.step for m in history]
    assert len(history) > 10 and steps == sorted(steps) and steps[-1] <= 2500  # step = env steps
    assert len(client.get_metric_history(run.info.run_id, "balancer/pair_accuracy")) >= 2
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"config.toml", "command.txt", "policy.pt", "weight_net.pt", "eval_trace.csv"} <= artifacts
    local = Path(client.download_artifacts(run.info.run_id, "eval_trace.csv"))
    trace = pd.read_csv(local)
    for col in ("tick", "cell", "battery", "action", "deliveries", "charges", "w_deliveries", "w_charges"):
        assert col in trace.columns
    assert (trace["w_deliveries"] + trace["w_charges"]).round(5).eq(1).all()
    assert trace["r_deliveries"].sum() == metrics["eval/deliveries"]


def test_eval_reloads_the_policy_and_logs_to_the_same_run(store):
    assert CliRunner().invoke(app, train_args(store, "--scheme", "dynamic", "--delta", "5")).exit_code == 0
    client, (run,) = runs(store)
    result = CliRunner().invoke(app, ["eval", run.info.run_id, "--episodes", "2", "--tracking-uri", store])
    assert result.exit_code == 0, result.output
    history = client.get_metric_history(run.info.run_id, "eval/deliveries")
    assert len(history) == 2 and history[0].value == history[1].value  # deterministic game, same policy
    assert "eval/trace_2ep.csv" in {a.path for a in client.list_artifacts(run.info.run_id, "eval")}


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--env", "mars"], "unknown env 'mars'; allowed: delivery"),
        (
            ["--scheme", "magic"],
            "Invalid value for '--scheme': 'magic' is not one of 'main', 'fixed', 'dynamic', 'oprl'",
        ),
        (["--scheme", "fixed", "--weights", "0.2,0.3,0.5"], "got 3 weights"),
        (["--scheme", "fixed", "--weights", "0.2,abc"], "--weights '0.2,abc': expected comma-separated numbers"),
        (["--set", "total_steps"], "expected path=value"),
        (["--set", "total_steps=0"], "total_steps: must be >= 1, got 0"),
        (["--set", "total_steps=-10"], "total_steps: must be >= 1, got -10"),
        (["--scheme", "oprl", "--set", "scheme.oprl.retain=500"], "K must be < M"),
        (["--set", "dqn.batch_sise=3"], "did you mean 'dqn.batch_size'"),
        (["--gamma", "abc"], "Invalid value for '--gamma'"),
        (["--budget", "huge"], "unknown budget 'huge'"),
        (["--env", "doom", "--scheme", "dynamic", "--rule", "eq10"], "eq10 reads the feature(s) battery"),
        (["--env", "doom", "--scheme", "dynamic", "--rule", "eq13"], "'eq13' is not one of 'eq10', 'eq11', 'eq12'"),
        (
            ["--scheme", "dynamic", "--rule", "eq10", "--delta", "1e400"],
            "scheme.delta: must be a finite number, got inf",
        ),
        (["--gamma", "inf"], "gamma: must be a finite number, got inf"),
        (["--set", "gamma=nan"], "gamma: must be a finite number, got nan"),
        (["--scheme", "fixed", "--weights", "0.5,inf"], "scheme.weights[1]: must be a finite number, got inf"),
        (["--env", "doom", "--set", "learner=dqn"], "dqn needs a flat vector observation"),
        (["--env", "doom", "--set", "doom.scenario.max_ammo=0"], "max_ammo must be >= 1, got 0"),
        (["--env", "doom", "--set", "doom.scenario.acid_dmg=1"], "did you mean 'doom.scenario.acid_damage'"),
        (["--env", "doom", "--set", "env_workers=99"], "env_workers: must be in 0..n_envs (16), got 99"),
        (["--env", "doom", "--set", "a2c.cnn=resnet"], "unknown cnn 'resnet'; allowed: small, nature"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_creates_no_run(tmp_path, args, needle):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    proc = oprl_cli("train", "--tracking-uri", store, *args)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not (tmp_path / "mlruns").exists()  # no store, so no run


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["compare", "everything"], "'everything' is not one of 'baselines', 'ablation'"),
        (["compare", "baselines", "--backend", "slurm"], "'slurm' is not one of 'local', 'ray'"),
        (["compare", "baselines", "--workers", "0"], "--workers 0: must be >= 1"),
        (["compare", "baselines", "--only", "nope"], "--only 'nope': unknown grid for env 'delivery'"),
        (
            ["compare", "baselines", "--only", "main:gamma0.5"],
            "--only 'main:gamma0.5': grid 'main' has no setting 'gamma0.5'; allowed: gamma0.9, gamma0.95, gamma0.99",
        ),
        (["compare", "baselines", "--seeds", "0"], "--seeds 0: must be >= 1"),
        (["compare", "baselines", "--budget", "huge"], "unknown budget 'huge'"),
        (["table", "--env", "mars"], "unknown env 'mars' for tables"),
        (["table", "--format", "docx"], "'docx' is not one of 'markdown', 'csv', 'latex'"),
    ],
)
def test_sweep_and_table_bad_input_is_one_line(tmp_path, args, needle):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    proc = oprl_cli(*args, "--tracking-uri", store)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr


def test_eval_of_an_unknown_run_id_is_one_line(store):
    CliRunner().invoke(app, train_args(store, "--set", "total_steps=300"))  # make the store exist
    proc = oprl_cli("eval", "0123456789abcdef", "--tracking-uri", store)
    assert proc.returncode == 2 and proc.stderr.strip().startswith("error: unknown run id '0123456789abcdef'")
    assert "Traceback" not in proc.stderr


def test_runs_lists_finished_runs_from_the_store(store, tmp_path):
    for seed in ("0", "1"):
        assert CliRunner().invoke(app, train_args(store, "--seed", seed)).exit_code == 0
    out = tmp_path / "runs.md"
    result = CliRunner().invoke(app, ["runs", "--tracking-uri", store, "--out", str(out)])
    assert result.exit_code == 0, result.output
    text = out.read_text()
    assert "delivery__main__gamma0.95__s0" in text and "delivery__main__gamma0.95__s1" in text
    client, found = runs(store)
    evals = sorted(r.data.metrics["eval/deliveries"] for r in found)
    # the per-setting row aggregates the two seeds' greedy deliveries
    row = re.search(r"\| main\s+\| gamma0\.95\s+\|\s+2 \|\s+([\d.]+) \|", text)
    assert row and float(row.group(1)) == pytest.approx(sum(evals) / 2)
    empty = CliRunner().invoke(app, ["runs", "--budget", "paper", "--tracking-uri", store])
    assert empty.exit_code == 1


DOOM_SETS = [
    "total_steps=1200",
    "n_envs=4",
    "env_workers=2",
    "a2c.n_steps=5",
    "eval_episodes=1",
    "doom.scenario.episode_steps=150",
    "scheme.oprl.capacity=4",
    "scheme.oprl.retain=2",
    "scheme.oprl.weight_updates=5",
]


def test_doom_train_eval_record_and_table(store, tmp_path):
    # DOOM_SETS as a budget of the real grids, so that the table finds the run as the oprl grid's seed 0
    experiments = tmp_path / "experiments.toml"
    data = tomllib.loads(EXPERIMENTS.read_text())
    data["doom"]["budgets"]["tiny"] = dict(parse_set(item) for item in DOOM_SETS)
    experiments.write_text(tomli_w.dumps(data))
    args = ["train", "--env", "doom", "--scheme", "oprl", "--budget", "tiny", "--tracking-uri", store]
    result = CliRunner().invoke(app, [*args, "--experiments", str(experiments)])
    assert result.exit_code == 0, result.output
    client = MlflowClient(store)
    (run,) = client.search_runs([client.get_experiment_by_name("oprl-doom").experiment_id])
    assert run.info.status == "FINISHED" and run.info.run_name == "doom__oprl__M4-K2__s0"
    assert {"policy.pt", "weight_net.pt", "eval_trace.csv", "config.toml"} <= {
        a.path for a in client.list_artifacts(run.info.run_id)
    }
    assert run.data.params["learner"] == "a2c" and run.data.params["scheme.oprl.capacity"] == "4"

    result = CliRunner().invoke(app, ["eval", run.info.run_id, "--record", "--tracking-uri", store])
    assert result.exit_code == 0, result.output
    local = client.download_artifacts(run.info.run_id, "eval/episode.gif", str(tmp_path))
    from PIL import Image

    gif = Image.open(local)
    assert gif.n_frames >= 2 and gif.size[0] == 480  # 160 px frames enlarged 3x, counters above

    out = tmp_path / "results"
    result = CliRunner().invoke(
        app,
        ["table", "--env", "doom", "--budget", "tiny", "--out", str(out), "--tracking-uri", store,
         "--experiments", str(experiments)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    table3 = (out / "doom" / "table3.md").read_text()
    assert "scripted reference agent" in table3 and "84" in table3  # the paper's OP-RL kills, beside ours
    assert all((out / "doom" / name).exists() for name in ("fig8a.png", "fig8b.png", "fig10.png", "README.md"))
    # OP-RL's weights per run, and its balancer diagnostics over training (issue 16, item 1)
    weights = (out / "doom" / "weights.md").read_text()
    row = re.search(r"\| M4-K2\s+\|\s+0 \|\s+(\d+) \|", weights)
    assert row and "corr(health, w_kills)" in weights, weights
    assert (out / "doom" / "balancer.png").exists()


def test_record_refuses_an_env_without_frames(store):
    assert CliRunner().invoke(app, train_args(store, "--set", "total_steps=300")).exit_code == 0
    _, (run,) = runs(store)
    proc = oprl_cli("eval", run.info.run_id, "--record", "--tracking-uri", store)
    assert proc.returncode == 2 and "cannot render frames" in proc.stderr and "Traceback" not in proc.stderr
