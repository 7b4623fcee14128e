"""The frame channel: one view frame in shared memory, written by the control side.

The control thread (in the server process) writes what the 3D views show into a
``multiprocessing.shared_memory`` block; the view process reads it. One writer,
any number of readers, no locks between them: a seqlock. The sequence counter
is odd while a write is in progress and goes up by 2 per write; a reader copies
the frame, then checks that the counter was even and did not change meanwhile,
and otherwise retries a few times or keeps its previous frame. The writer never
waits for a reader.

Layout (little-endian, native alignment), sized for ``capacity`` bodies:

=========  ======================  ==================================================
offset     type                    contents
=========  ======================  ==================================================
0          int64[8] header         seq, frame counter, task index (into
                                   ``sim.tasks.TASK_NAMES``; -1 unknown), nbody,
                                   show_alpha (0/1), capacity, magic, layout version
64         float64[28]             alpha, p_tcp (3), p_goal (3), a_user (3),
                                   a_robot (3), a_out (3): m, m/s, base frame;
                                   goal posterior (3), candidate goals (3 x 3, m):
                                   goal inference, NaN where unused
288        float64[capacity, 3]    xpos: bodies' world positions (m), first nbody rows
...        float64[capacity, 4]    xquat: bodies' world orientations (w, x, y, z)
=========  ======================  ==================================================

A write is a dozen slice assignments into preallocated numpy views (no
allocation, no pickling): a few microseconds. Ordering: the counter is stored
before and after the payload by plain stores, which x86-64's memory model keeps
in order (and CPython does not reorder); on weakly ordered CPUs a torn frame
could in principle slip through, which would cost one odd-looking frame, no more.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

MAGIC = 0x534F_4156_4945_5700  # "SOAVIEW\0"
LAYOUT_VERSION = 2
_HEADER_LEN = 8
_VEC_LEN = 28
_H_SEQ, _H_FRAME, _H_TASK, _H_NBODY, _H_SHOW, _H_CAP, _H_MAGIC, _H_VERSION = range(8)
_V_ALPHA = 0
_V_P_TCP = slice(1, 4)
_V_P_GOAL = slice(4, 7)
_V_A_USER = slice(7, 10)
_V_A_ROBOT = slice(10, 13)
_V_A_OUT = slice(13, 16)
_V_POSTERIOR = slice(16, 19)
_V_CANDIDATES = slice(19, 28)
#: Most candidate goals a frame carries (goal inference).
MAX_CANDIDATES = 3
_NAN_POSTERIOR = np.full(MAX_CANDIDATES, math.nan)
_NAN_POSTERIOR.flags.writeable = False
_NAN_CANDIDATES = np.full(3 * MAX_CANDIDATES, math.nan)
_NAN_CANDIDATES.flags.writeable = False
_XPOS_OFFSET = 8 * (_HEADER_LEN + _VEC_LEN)
#: How often a reader retries when it caught a write in progress (then keeps its frame).
READ_TRIES = 8


_SPARE = np.zeros(3)  # stands in for the vector views once the memory is unmapped


def channel_size(capacity: int) -> int:
    """Bytes needed for a channel of ``capacity`` bodies."""
    return _XPOS_OFFSET + 8 * 7 * capacity


@dataclass(frozen=True, slots=True, eq=False)
class ChannelFrame:
    """One consistent frame as read from the channel (the arrays are the reader's copies).

    ``frame`` is the writer's frame counter (1 for the first write); ``task_index``
    indexes ``sim.tasks.TASK_NAMES`` (-1: unknown); ``xpos`` (nbody, 3) and ``xquat``
    (nbody, 4) as in ``mujoco.MjData``; the vectors (3,) as in
    :class:`backend.view.frame.ViewFrame`.
    """

    frame: int
    task_index: int
    show_alpha: bool
    alpha: float
    p_tcp: FloatArray
    p_goal: FloatArray
    a_user: FloatArray
    a_robot: FloatArray
    a_out: FloatArray
    xpos: FloatArray
    xquat: FloatArray
    #: Goal inference's posterior (3,) and candidates (3, 3) in m; NaN where unused.
    goal_posterior: FloatArray
    goal_candidates: FloatArray


class FrameChannel:
    """A frame in shared memory: :meth:`create` (the writer's side) or :meth:`attach`.

    The creator owns the segment: :meth:`close` then :meth:`unlink` it (or
    :meth:`destroy`, both). Only one thread of one process may :meth:`write`; any
    may :meth:`read` (each reader keeps its own previous frame).
    """

    def __init__(self, shm: shared_memory.SharedMemory, *, owner: bool) -> None:
        self._shm = shm
        self.owner = owner
        self.name = shm.name
        buf = shm.buf
        header = np.ndarray((_HEADER_LEN,), dtype=np.int64, buffer=buf)
        if owner:
            header[:] = 0
            header[_H_TASK] = -1
            header[_H_CAP] = (shm.size - _XPOS_OFFSET) // (8 * 7)
            header[_H_MAGIC] = MAGIC
            header[_H_VERSION] = LAYOUT_VERSION
        problem = None
        if int(header[_H_MAGIC]) != MAGIC or int(header[_H_VERSION]) != LAYOUT_VERSION:
            problem = (
                f"shared memory {shm.name!r} is not a view frame channel (layout "
                f"{LAYOUT_VERSION}); was it made by FrameChannel.create?"
            )
        elif int(header[_H_CAP]) < 1 or channel_size(int(header[_H_CAP])) > shm.size:
            problem = f"shared memory {shm.name!r} is smaller than its header says"
        if problem is not None:
            del header  # (no view may outlive the mapping)
            shm.close()
            raise ValueError(problem)
        self.capacity = int(header[_H_CAP])
        self._header: npt.NDArray[np.int64] | None = header
        self._vec: FloatArray | None = np.ndarray(
            (_VEC_LEN,), dtype=np.float64, buffer=buf, offset=8 * _HEADER_LEN
        )
        self._xpos: FloatArray | None = np.ndarray(
            (self.capacity, 3), dtype=np.float64, buffer=buf, offset=_XPOS_OFFSET
        )
        self._xquat: FloatArray | None = np.ndarray(
            (self.capacity, 4),
            dtype=np.float64,
            buffer=buf,
            offset=_XPOS_OFFSET + 8 * 3 * self.capacity,
        )
        if owner:
            self._vec[:] = math.nan
            self._xpos[:] = 0.0
            self._xquat[:] = 0.0
        vec = self._vec
        self._p_tcp, self._p_goal = vec[_V_P_TCP], vec[_V_P_GOAL]
        self._a_user, self._a_robot, self._a_out = vec[_V_A_USER], vec[_V_A_ROBOT], vec[_V_A_OUT]
        self._body_views: dict[int, tuple[FloatArray, FloatArray]] = {}
        self._seq = int(header[_H_SEQ]) & ~1
        self._frame = int(header[_H_FRAME])
        # Taken (without waiting) by each write and (waiting) by close: a write never
        # touches unmapped memory, and never blocks on anything but a closing channel.
        self._write_lock = threading.Lock()
        self._closed = False
        #: Writes dropped: too many bodies, or the channel closing.
        self.dropped = 0
        #: Reads that caught a write in progress and retried.
        self.read_retries = 0
        #: Reads that gave up (the reader kept its previous frame).
        self.read_misses = 0
        self._last_seq = -1
        self._last: ChannelFrame | None = None

    @classmethod
    def create(cls, capacity: int) -> FrameChannel:
        """A new channel for up to ``capacity`` bodies (a new ``/dev/shm`` segment)."""
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1 body, got {capacity!r}")
        shm = shared_memory.SharedMemory(create=True, size=channel_size(int(capacity)))
        try:
            return cls(shm, owner=True)
        except BaseException:
            shm.close()
            shm.unlink()
            raise

    @classmethod
    def attach(cls, name: str) -> FrameChannel:
        """The existing channel ``name`` (to read it)."""
        return cls(shared_memory.SharedMemory(name=name), owner=False)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def frames_written(self) -> int:
        """Frames written through this object (the counter, for a reader: as last read)."""
        return self._frame

    # -- the writer --------------------------------------------------------------------

    def write(
        self,
        *,
        task_index: int,
        xpos: FloatArray,
        xquat: FloatArray,
        alpha: float,
        show_alpha: bool,
        p_tcp: npt.ArrayLike,
        p_goal: npt.ArrayLike,
        a_user: npt.ArrayLike,
        a_robot: npt.ArrayLike,
        a_out: npt.ArrayLike,
        goal_posterior: npt.ArrayLike = _NAN_POSTERIOR,
        goal_candidates: npt.ArrayLike = _NAN_CANDIDATES,
    ) -> bool:
        """Publish one frame; returns whether it was written. Never blocks.

        ``goal_posterior`` (3,) and ``goal_candidates`` (9,: three points, m) carry
        goal inference's belief for the experimenter's view, NaN-padded.

        ``xpos`` (nbody, 3) and ``xquat`` (nbody, 4) (``MjData.xpos``/``xquat``
        themselves: they are copied); the vectors (3,). A frame with more bodies
        than the capacity, or a write while the channel closes, is dropped
        (counted in :attr:`dropped`). Shape errors raise ``ValueError`` before
        anything is written.
        """
        if not self._write_lock.acquire(blocking=False):
            self.dropped += 1
            return False
        try:
            header, vec = self._header, self._vec
            xp, xq = self._xpos, self._xquat
            if self._closed or header is None or vec is None or xp is None or xq is None:
                self.dropped += 1
                return False
            nbody = len(xpos)
            if nbody > self.capacity or len(xquat) != nbody:
                self.dropped += 1
                if self.dropped <= 5:
                    log.error(
                        "frame of %d/%d bodies does not fit the channel (%d): dropped",
                        nbody,
                        len(xquat),
                        self.capacity,
                    )
                return False
            views = self._body_views.get(nbody)
            if views is None:
                views = self._body_views[nbody] = (xp[:nbody], xq[:nbody])
            seq = self._seq + 1
            header[_H_SEQ] = seq  # odd: writing
            try:
                views[0][...] = xpos
                views[1][...] = xquat
                vec[_V_ALPHA] = alpha
                self._p_tcp[...] = p_tcp
                self._p_goal[...] = p_goal
                self._a_user[...] = a_user
                self._a_robot[...] = a_robot
                self._a_out[...] = a_out
                vec[_V_POSTERIOR] = goal_posterior
                vec[_V_CANDIDATES] = goal_candidates
                header[_H_TASK] = task_index
                header[_H_NBODY] = nbody
                header[_H_SHOW] = 1 if show_alpha else 0
                self._frame += 1
                header[_H_FRAME] = self._frame
            finally:
                # Even again, whatever happened: a reader never waits on a failed write
                # (a half-written frame then reads as consistent, hence the checks above).
                self._seq = seq + 1
                header[_H_SEQ] = self._seq
            return True
        finally:
            self._write_lock.release()

    # -- a reader ----------------------------------------------------------------------

    def read(self) -> ChannelFrame | None:
        """The newest consistent frame, or None before the first write.

        Returns the very same object again while nothing new was written. When
        every try catches a write in progress, returns the previous frame.
        """
        header, vec = self._header, self._vec
        xp, xq = self._xpos, self._xquat
        if self._closed or header is None or vec is None or xp is None or xq is None:
            return self._last
        for _ in range(READ_TRIES):
            seq = int(header[_H_SEQ])
            if seq == self._last_seq:
                return self._last
            if seq & 1:
                self.read_retries += 1
                continue
            frame = int(header[_H_FRAME])
            task = int(header[_H_TASK])
            nbody = int(header[_H_NBODY])
            show = bool(header[_H_SHOW])
            values = vec.copy()
            if not 0 <= nbody <= self.capacity:
                nbody = 0  # torn (rejected below) or never written
            xpos = xp[:nbody].copy()
            xquat = xq[:nbody].copy()
            if int(header[_H_SEQ]) != seq:
                self.read_retries += 1
                continue
            if frame == 0:  # created, never written
                self._last_seq = seq
                return None
            self._last_seq = seq
            self._frame = frame
            self._last = ChannelFrame(
                frame=frame,
                task_index=task,
                show_alpha=show,
                alpha=float(values[_V_ALPHA]),
                p_tcp=values[_V_P_TCP],
                p_goal=values[_V_P_GOAL],
                a_user=values[_V_A_USER],
                a_robot=values[_V_A_ROBOT],
                a_out=values[_V_A_OUT],
                xpos=xpos,
                xquat=xquat,
                goal_posterior=values[_V_POSTERIOR],
                goal_candidates=values[_V_CANDIDATES].reshape(MAX_CANDIDATES, 3),
            )
            return self._last
        self.read_misses += 1
        return self._last

    # -- life cycle ----------------------------------------------------------------------

    def close(self) -> None:
        """Unmap the memory here (idempotent); later writes are dropped, reads keep the last."""
        with self._write_lock:  # waits for a write in flight (microseconds)
            if self._closed:
                return
            self._closed = True
            self._header = self._vec = self._xpos = self._xquat = None
            self._p_tcp = self._p_goal = self._a_user = self._a_robot = self._a_out = _SPARE
            self._body_views.clear()
        try:
            self._shm.close()
        except BufferError:  # a view escaped somewhere: leave the mapping to the GC
            log.warning("frame channel %s: memory still in use, left mapped", self.name)

    def unlink(self) -> None:
        """Remove the segment's name (the creator's job; idempotent)."""
        with contextlib.suppress(FileNotFoundError):
            self._shm.unlink()

    def destroy(self) -> None:
        """:meth:`close` and :meth:`unlink`."""
        try:
            self.close()
        finally:
            self.unlink()

    def __enter__(self) -> FrameChannel:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.owner:
            self.destroy()
        else:
            self.close()
