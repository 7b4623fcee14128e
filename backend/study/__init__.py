"""The study: participants, their plans, the guided runner, the tablet and its instruments."""
