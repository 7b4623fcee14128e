"""The shared-memory frame channel: what is written is what is read, or nothing torn."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from multiprocessing import shared_memory

import numpy as np
import pytest

from backend.view.channel import FrameChannel, channel_size
from sim.twin import Twin


@pytest.fixture
def channel() -> Iterator[FrameChannel]:
    ch = FrameChannel.create(24)
    yield ch
    ch.destroy()


def write(ch: FrameChannel, twin: Twin, *, alpha: float = 0.25, task: int = 3) -> bool:
    d = twin.data
    return ch.write(
        task_index=task,
        xpos=d.xpos,
        xquat=d.xquat,
        alpha=alpha,
        show_alpha=True,
        p_tcp=twin.tcp_position(),
        p_goal=(0.79, 0.1, 0.1),
        a_user=(0.1, 0.0, 0.0),
        a_robot=(0.0, 0.05, 0.0),
        a_out=(0.05, 0.025, 0.0),
    )


def test_a_reader_gets_what_was_written_and_the_same_object_until_the_next_write(
    channel: FrameChannel, twin: Twin
) -> None:
    reader = FrameChannel.attach(channel.name)
    try:
        assert reader.capacity == 24 and reader.read() is None  # nothing written yet
        assert write(channel, twin)
        frame = reader.read()
        assert frame is not None and reader.read() is frame
        n = twin.model.nbody
        assert frame.frame == 1 and frame.task_index == 3 and frame.show_alpha
        assert frame.xpos.shape == (n, 3) and np.array_equal(frame.xpos, twin.data.xpos)
        assert np.array_equal(frame.xquat, twin.data.xquat)
        assert frame.alpha == 0.25 and np.allclose(frame.p_tcp, twin.tcp_position())
        assert np.allclose(frame.p_goal, (0.79, 0.1, 0.1))
        assert np.allclose(frame.a_out, (0.05, 0.025, 0.0))
        assert np.isnan(frame.goal_posterior).all() and np.isnan(frame.goal_candidates).all()
        twin.step(np.array([0.05, 0.0, 0.0]), 0.02)
        assert write(channel, twin, alpha=math.nan)
        newer = reader.read()
        assert newer is not frame and newer is not None and newer.frame == 2
        assert math.isnan(newer.alpha) and not np.array_equal(newer.xpos, frame.xpos)
        assert frame.frame == 1, "frames read are copies"
    finally:
        reader.close()


def test_a_write_in_progress_is_never_read(channel: FrameChannel, twin: Twin) -> None:
    reader = FrameChannel.attach(channel.name)
    try:
        write(channel, twin, alpha=0.1)
        first = reader.read()
        write(channel, twin, alpha=0.2)
        header = channel._header
        assert header is not None
        header[0] += 1  # as if the writer were halfway through a frame
        assert reader.read() is first  # keeps the previous frame, after a few tries
        assert reader.read_retries >= 1 and reader.read_misses >= 1
        header[0] += 1  # ... and done
        second = reader.read()
        assert second is not None and second.alpha == 0.2
    finally:
        reader.close()


def test_frames_that_do_not_fit_and_writes_after_close_are_dropped(twin: Twin) -> None:
    small = FrameChannel.create(4)
    try:
        assert not write(small, twin)  # 23 bodies into 4
        assert small.dropped == 1 and small.frames_written == 0
    finally:
        small.destroy()
    assert not write(small, twin) and small.dropped == 2  # closed: dropped, not a crash
    assert small.name not in os.listdir("/dev/shm")
    small.destroy()  # idempotent
    with pytest.raises(ValueError, match="capacity"):
        FrameChannel.create(0)


def test_attaching_to_something_else_is_refused() -> None:
    other = shared_memory.SharedMemory(create=True, size=channel_size(24))
    try:
        with pytest.raises(ValueError, match="not a view frame channel"):
            FrameChannel.attach(other.name)
    finally:
        other.close()
        other.unlink()


def test_goal_inferences_belief_goes_through_the_channel(channel: FrameChannel, twin: Twin) -> None:
    reader = FrameChannel.attach(channel.name)
    try:
        assert channel.write(
            task_index=3,
            xpos=twin.data.xpos,
            xquat=twin.data.xquat,
            alpha=0.5,
            show_alpha=True,
            p_tcp=twin.tcp_position(),
            p_goal=(0.79, 0.1, 0.1),
            a_user=(0.1, 0.0, 0.0),
            a_robot=(0.0, 0.05, 0.0),
            a_out=(0.05, 0.025, 0.0),
            goal_posterior=(0.2, 0.3, 0.5),
            goal_candidates=np.arange(9, dtype=float),
        )
        frame = reader.read()
        assert frame is not None
        assert np.array_equal(frame.goal_posterior, (0.2, 0.3, 0.5))
        assert np.array_equal(frame.goal_candidates, np.arange(9.0).reshape(3, 3))
    finally:
        reader.close()
