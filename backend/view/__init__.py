"""The live 3D views: the twin in viser, for the participant and for the experimenter.

They run in a process of their own (a viser frame costs milliseconds of Python,
which on the server's GIL made the 500 Hz control loop late):

``process``: :class:`~backend.view.process.ViewProcess`, the server's side (what
``backend.runtime`` starts, as ``service.ViewService``): starts the view process,
publishes frames from the control loop's tick listener. ``channel``: the frame
in shared memory between the two (a seqlock). ``child``: the view process itself.
``scene``: a MuJoCo model's bodies and visual geoms as a viser node tree.
``displays``: the participant's display and the experimenter's view (two servers).
``frame``: the snapshot both show. ``publisher``: the thread that feeds them.
``service``: ``ViewService``, and the same views on threads (for comparison).
``probe``: a minimal websocket client that reads what a browser is sent.
``bench``: the loop-beside-the-view benchmark (``python -m backend.view.bench``).
"""
