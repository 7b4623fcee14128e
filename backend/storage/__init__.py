"""The study database: models, migrations, the background sample writer, trials, CSV export.

- ``models``: the SQLAlchemy tables (trials, samples, events) and the NULL/UTC conventions.
- ``db``: ``make_engine``, ``upgrade`` (Alembic to head, in-process), sessions.
- ``writer``: ``SampleWriter``, the non-blocking recorder for the control loop.
- ``repository``: trials (create, finish with metrics, recover), events.
- ``store``: ``DatabaseTrialStore``, all of the above for the running service.
- ``export``: streaming CSV export with a codebook; ``bench``: its and the writer's benchmarks.
"""
