"""``soalab plan``: the plan a seed gives, for a person to read or as one JSON line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from backend.cli import main
from backend.study.plan import GENERATOR, MAX_SEED, PLAN_VERSION, draw_plan

REPO = Path(__file__).resolve().parents[2]
JSON_KEYS = {
    "seed",
    "plan_version",
    "generator",
    "perception_rounds",
    "final_training",
    "preference_trials",
    "steps",
}


def test_json_is_only_the_plan_as_one_line(capsys: pytest.CaptureFixture[str]):
    assert main(["plan", "--seed", "3", "--json"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    lines = out.splitlines()
    assert len(lines) == 1
    data = json.loads(lines[-1])
    assert data == draw_plan(3).to_json_dict()
    assert set(data) >= JSON_KEYS
    assert [r["round"] for r in data["perception_rounds"]] == [1, 2, 3, 4, 5]
    for r in data["perception_rounds"]:
        assert {"round", "alpha_first", "alpha_second", "delta"} <= set(r)
    for key in ("final_training", "preference_trials"):
        assert all(set(c) == {"task", "goal"} for c in data[key])


def test_human_output_lists_the_header_rounds_orders_and_every_step(
    capsys: pytest.CaptureFixture[str],
):
    assert main(["plan", "--seed", "12345"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    plan = draw_plan(12345)
    lines = out.splitlines()
    assert GENERATOR in lines[0]
    assert f"version {PLAN_VERSION}" in lines[0]
    assert "seed 12345" in lines[0]
    header = next(i for i, line in enumerate(lines) if "α first" in line)
    assert "α second" in lines[header] and "Δ" in lines[header]
    for r, line in zip(plan.perception_rounds, lines[header + 1 : header + 6], strict=True):
        assert line.split() == [
            str(r.round),
            f"{r.alpha_first:.2f}",
            f"{r.alpha_second:.2f}",
            f"{r.delta:.2f}",
        ]
    final = lines.index("final training:")
    assert lines[final + 1 : final + 5] == [
        f"  {i}. {c.task} {c.goal}" for i, c in enumerate(plan.final_training, start=1)
    ]
    preference = lines.index("preference trials:")
    assert lines[preference + 1 : preference + 9] == [
        f"  {i}. {c.task} {c.goal}" for i, c in enumerate(plan.preference_trials, start=1)
    ]
    steps = lines[lines.index("steps") + 1 :]
    assert len(steps) == len(plan.steps)
    for step, line in zip(plan.steps, steps, strict=True):
        assert line.split()[:3] == [str(step.index), step.phase, step.kind]
        assert step.title in line
        assert ("[α " in line) == (step.kind == "trial")
        assert (", repeatable]" in line) == step.repeatable
        assert (", recorded]" in line) == step.data_collection
    assert "[α fixed 0, hidden, repeatable]" in steps[3]
    assert steps[-1].endswith("[α dial from 0.5, shown, recorded]")
    first_perception = plan.step("perception/round-1/trial-1")
    assert f"[α fixed {first_perception.alpha:g}, hidden]" in steps[first_perception.index]


@pytest.mark.parametrize("bad", ["-1", str(MAX_SEED + 1), "1.5", "abc", "", "True"])
def test_a_bad_seed_is_a_usage_error(bad: str, capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--seed", bad, "--json"])
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert "--seed" in err
    assert f"a seed is an integer from 0 to {MAX_SEED}" in err
    assert repr(bad) in err


def test_the_seed_is_required(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as exc:
        main(["plan"])
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert "--seed" in err


@pytest.mark.skipif(shutil.which("uv") is None, reason="needs uv on PATH")
def test_the_console_script_prints_the_plan_as_the_last_stdout_line():
    result = subprocess.run(
        ["uv", "run", "soalab", "plan", "--seed", "3", "--json"],
        cwd=REPO,
        env=os.environ.copy(),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout.splitlines()[-1])
    assert set(data) >= JSON_KEYS
    assert data == draw_plan(3).to_json_dict()
