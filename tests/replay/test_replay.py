"""Trial replay on real recorded twin trials: what it reads, how it poses the arm, scrubbing.

The reference is always the database itself (rows read here with SQLAlchemy),
never the replay's own reading of it.
"""

from __future__ import annotations

import math
import shutil
import time

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.cli import main
from backend.replay.pose import RecordedPose
from backend.replay.recording import (
    ReplayError,
    TrialRecording,
    load_from_database,
    load_from_export,
)
from backend.replay.view import ReplayView
from backend.storage.db import make_engine, upgrade
from backend.storage.models import SampleRow
from backend.storage.repository import Repository
from backend.view.probe import ViserProbe, node_messages

Q = [f"q{i}" for i in range(1, 8)]


def _rows(url: str, trial_id: int) -> list[SampleRow]:
    engine = make_engine(url)
    try:
        with Session(engine) as session:
            return list(
                session.scalars(
                    select(SampleRow).where(SampleRow.trial_id == trial_id).order_by(SampleRow.tick)
                ).all()
            )
    finally:
        engine.dispose()


def _row_at(rows: list, t: float):
    """The last recorded row at or before loop time ``t`` (the first before the first)."""
    before = [r for r in rows if r.t <= t]
    return before[-1] if before else rows[0]


@pytest.fixture(scope="module")
def first(recorded_study) -> TrialRecording:
    return load_from_database(recorded_study.url, recorded_study.trial_ids[0])


def test_the_replay_reads_every_sample_of_the_trial_from_the_database(recorded_study, first):
    rows = _rows(recorded_study.url, first.trial_id)
    assert len(first) == len(rows) > 1000
    assert first.tick.tolist() == [r.tick for r in rows]
    np.testing.assert_array_equal(first.t, [r.t for r in rows])
    np.testing.assert_array_equal(first.q, [[getattr(r, q) for q in Q] for r in rows])
    np.testing.assert_array_equal(first.alpha, [r.alpha for r in rows])
    theta = np.array([math.nan if r.theta_d is None else r.theta_d for r in rows])
    np.testing.assert_array_equal(first.theta_d, theta)
    assert first.task == "cylinder" and first.goal == "near"
    assert first.trial["alpha_mode"] == "dial"
    assert first.missing == ()


def test_csv_and_parquet_exports_replay_the_same_samples_as_the_database(recorded_study, first):
    for export in (recorded_study.csv_export, recorded_study.parquet_export):
        rec = load_from_export(export, first.trial_id)
        assert rec.tick.tolist() == first.tick.tolist(), export
        for name in ("t", "q", "gripper_opening", "p_tcp", "alpha", "alpha_used", "theta_d"):
            np.testing.assert_allclose(
                getattr(rec, name), getattr(first, name), rtol=1e-12, atol=0, err_msg=name
            )
        assert rec.grasp_phase == first.grasp_phase
        assert rec.task == first.task and rec.goal == first.goal


@pytest.mark.parametrize("fraction", [0.0, 0.13, 0.5, 0.77, 1.0])
def test_the_arm_is_set_to_the_recorded_joints_at_a_given_time(recorded_study, first, fraction):
    rows = _rows(recorded_study.url, first.trial_id)
    t = rows[0].t + fraction * (rows[-1].t - rows[0].t) + 1e-4
    row = _row_at(rows, t)
    pose = RecordedPose(first)
    pose.show_time(t)
    np.testing.assert_array_equal(pose.joints, [getattr(row, q) for q in Q])
    # Not re-simulated: the kinematics of the recorded joints put the TCP where it was
    # recorded, and the gripper at the recorded opening.
    recorded_tcp = [row.p_tcp_x, row.p_tcp_y, row.p_tcp_z]
    np.testing.assert_allclose(pose.tcp_position, recorded_tcp, atol=1e-9)
    assert pose.gripper_opening == pytest.approx(row.gripper_opening, abs=2e-4)


def test_the_gripper_follows_the_recorded_opening_through_the_grasp(first):
    pose = RecordedPose(first)
    closing = [i for i, p in enumerate(first.grasp_phase) if p in ("close", "lift")]
    assert closing, "the scripted trial grasped"
    for i in (closing[0], closing[len(closing) // 2], closing[-1], len(first) - 1):
        pose.show(i)
        assert pose.gripper_opening == pytest.approx(first.gripper_opening[i], abs=2e-4)


def test_scrubbing_to_t_shows_the_sample_at_t(recorded_study, first):
    rows = _rows(recorded_study.url, first.trial_id)
    t0 = rows[0].t
    with ReplayView([first], port=0) as view:
        for offset in (0.0, 0.0005, 1.0, 2.345, rows[len(rows) // 2].t - t0, 1e6, -5.0):
            (i,) = view.seek(offset)
            expected = _row_at(rows, t0 + offset)
            assert first.tick[i] == expected.tick, offset
            pane = view.panes[0]
            np.testing.assert_array_equal(pane.pose.joints, [getattr(expected, q) for q in Q])
            assert view.time_slider.value == pytest.approx(
                min(max(offset, 0.0), first.duration_s), abs=1e-3
            )
        # Exactly at a sample's time: that sample.
        k = len(rows) // 3
        (i,) = view.seek(rows[k].t - t0)
        assert first.tick[i] == rows[k].tick


def test_a_browser_is_sent_the_recorded_pose_when_scrubbing(first):
    with ReplayView([first], port=0) as view, ViserProbe("127.0.0.1", view.port) as probe:
        probe.initial_state()
        body = view.panes[0].scene.body_node("bracelet_link")
        i = len(first) // 2
        view.seek(float(first.t[i] - first.t_start))
        messages = probe.read_for(1.0)
        sent = [m for m in node_messages(messages, body) if m["type"] == "SetOrientationMessage"]
        assert sent, "the wrist's new orientation reached the browser"
        pose = view.panes[0].pose
        b = pose.model.body("bracelet_link").id
        parent = pose.model.body_parentid[b]
        qp, qc = pose.data.xquat[parent], pose.data.xquat[b]
        # The wrist's orientation in its parent's frame: conj(q_parent) * q_child.
        w1, v1 = qp[0], -qp[1:]
        w2, v2 = qc[0], qc[1:]
        local = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
        np.testing.assert_allclose(sent[-1]["wxyz"], local, atol=1e-6)


def test_two_trials_replay_side_by_side_on_one_time_line(recorded_study, first):
    second = load_from_database(recorded_study.url, recorded_study.trial_ids[1])
    with ReplayView([first, second], port=0) as view:
        assert len(view.panes) == 2
        assert view.clock.duration_s == pytest.approx(max(first.duration_s, second.duration_s))
        shown = view.seek(1.5)
        assert shown == [first.index_at(first.t_start + 1.5), second.index_at(second.t_start + 1.5)]
        np.testing.assert_array_equal(view.panes[1].pose.joints, second.q[shown[1]])
        names = {view.panes[0].scene.root, view.panes[1].scene.root}
        assert len(names) == 2
        # At the end of the time line, the shorter trial shows its last sample.
        shown = view.seek(view.clock.duration_s)
        assert shown == [len(first) - 1, len(second) - 1]


def test_playing_advances_through_the_samples_and_pausing_stops(first):
    with ReplayView([first], port=0) as view:
        view.clock.set_speed(4.0)
        view.play()
        deadline = 5.0
        start = time.monotonic()
        while view.panes[0].index < 100 and time.monotonic() - start < deadline:
            time.sleep(0.02)
        assert view.panes[0].index >= 100
        view.pause()
        held = view.panes[0].index
        time.sleep(0.3)
        assert view.panes[0].index == held
        assert not view.clock.playing


def test_an_unknown_trial_is_a_clear_error(recorded_study):
    with pytest.raises(ReplayError, match=r"no trial 9999 in .*trial ids up to"):
        load_from_database(recorded_study.url, 9999)
    for export in (recorded_study.csv_export, recorded_study.parquet_export):
        with pytest.raises(ReplayError, match=r"no trial 9999 in the export"):
            load_from_export(export, 9999)
    for bad in (0, -3, True, 1.5, "2"):
        with pytest.raises(ReplayError, match="trial id"):
            load_from_database(recorded_study.url, bad)  # type: ignore[arg-type]


def test_a_trial_without_samples_is_a_clear_error(tmp_path):
    url = f"sqlite:///{tmp_path / 'soalab.db'}"
    upgrade(url)
    engine = make_engine(url)
    try:
        trial_id = Repository(engine).create_trial(
            task="cylinder",
            goal="near",
            alpha_mode="dial",
            alpha_initial=0.5,
            control_rate_hz=500.0,
            robot="twin",
            settings={},
        )
    finally:
        engine.dispose()
    with pytest.raises(ReplayError, match=f"trial {trial_id} .* has no samples"):
        load_from_database(url, trial_id)


def test_an_export_that_is_not_there_is_a_clear_error(tmp_path):
    with pytest.raises(ReplayError, match="no such export"):
        load_from_export(tmp_path / "nowhere", 1)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReplayError, match=r"has no trials\.csv"):
        load_from_export(tmp_path / "empty", 1)


def test_the_command_line_refuses_a_bad_trial_id_with_one_line(recorded_study, capsys):
    code = main(["replay", "--data-dir", str(recorded_study.data_dir), "--trial", "9999"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("soalab: error: no trial 9999") and err.count("\n") == 1
    code = main(["replay", "--export", str(recorded_study.csv_export), "--trial", "9999"])
    assert code == 2
    assert "no trial 9999 in the export" in capsys.readouterr().err
    code = main(["replay", "--trial", "1"])
    assert code == 2
    assert "give either --export" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["replay", "--data-dir", str(recorded_study.data_dir), "--trial", "0"])


def test_the_object_is_drawn_at_its_recorded_pose(recorded_study, first):
    rows = _rows(recorded_study.url, first.trial_id)
    assert all(r.object_x is not None for r in rows), "the twin records the object's pose"
    lifted = max(rows, key=lambda r: r.object_z)
    start = rows[0]
    assert lifted.object_z > start.object_z + 0.02, "the scripted grasp lifted the object"
    pose = RecordedPose(first)
    assert "recorded pose" in pose.object_note
    pose.show_time(lifted.t)
    np.testing.assert_allclose(
        pose.object_position, [lifted.object_x, lifted.object_y, lifted.object_z], atol=1e-12
    )


def test_samples_without_the_object_pose_show_it_where_the_trial_placed_it(
    recorded_study, tmp_path
):
    data = tmp_path / "old"
    shutil.copytree(recorded_study.data_dir, data)
    url = f"sqlite:///{data / 'soalab.db'}"
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(
                SampleRow.__table__.update().values(
                    object_x=None,
                    object_y=None,
                    object_z=None,
                    object_quat_w=None,
                    object_quat_x=None,
                    object_quat_y=None,
                    object_quat_z=None,
                )
            )
    finally:
        engine.dispose()
    trial_id = recorded_study.trial_ids[0]
    rec = load_from_database(url, trial_id)
    assert not rec.object_recorded.any()
    pose = RecordedPose(rec)
    assert "not in these samples" in pose.object_note
    placed = pose.object_position
    pose.show(len(rec) - 1)  # after the lift: still where it was placed
    np.testing.assert_array_equal(pose.object_position, placed)
    # The arm replays all the same.
    np.testing.assert_array_equal(pose.joints, rec.q[-1])
