"""Trial replay: a recorded trial shown again in the experimenter's 3D view.

``recording``: a trial's samples read back from the study database or from an
export (:class:`~backend.replay.recording.TrialRecording`). ``pose``: the
twin's scene posed from a sample's recorded joint angles (kinematics only, no
physics). ``clock``: play, pause, scrub and speed. ``view``: the replay page
(viser), one trial or two side by side, with theta_d and alpha plotted over time.
``soalab replay`` (``backend.cli``) opens it; ``process``: the replay the panel
opens, that command in a child process of the service.
"""
