"""shimmylab's application: database, ingestion, calibration jobs, REST API, dashboard and command line.

It holds no physics: every model evaluation, feature and fit is :mod:`calibration`'s. What lives where:

- ``settings.py`` configuration (``SHIMMYLAB_*``); ``db.py`` engines and sessions; ``tables/`` the ORM tables;
  ``migrate.py`` Alembic in code; ``common.py`` JSON numbers, version, UTC timestamps, the id bound.
- ``ingest/``: ``units.py`` unit labels, ``record.py`` the record type and format rules, ``uff_listing.py`` UFF
  headers, listing and selection, ``uff.py`` UFF 58/58b files, ``text.py`` CSV/TXT,
  ``readers.py`` the dispatcher, ``channels.py`` record-to-role mapping and geometry, ``validate.py`` the file
  and sample checks, ``metadata.py`` the upload-metadata model and checks, ``preparation.py`` everything before
  the write,
  ``persistence.py`` the one write transaction, ``manifest.py`` bench directories, ``queries.py`` reading runs.
- ``gears/`` the gear registry; ``exclusions.py`` excluding runs; ``calibrations.py`` the calibration request
  model, run selection, stored calibrations (``calibration_queries.py`` reading them); ``runs.py`` the run
  listing, run and channel spectra and samples; ``forms.py`` the dashboard's condition forms; ``predictions.py``,
  ``maps.py`` and ``limit_cycles.py`` the use cases of predictions, stability maps and limit cycles,
  ``conditions.py`` their one envelope and domain check, ``prediction_cache.py`` their caches,
  ``compute_limit.py`` the wall-time limit of heavy computations (a pool of pre-forked workers) and the kernels'
  warm-up; ``errors.py`` the use cases' errors; ``bench_data/`` writing synthetic datasets; ``bootstrap.py`` the
  first start; ``client.py`` the typed Python client of the REST API (its answers ``client_answers.py``, its wire
  format ``client_http.py``); ``tables_export.py`` the table columns shared by the client's DataFrames and the
  CSV/Parquet exports, ``table_formats.py`` their writers.
- ``jobs/``: ``requests.py`` job rows and payloads, ``execute.py`` the job function and what is retried,
  ``schedules.py`` cron, ``runner.py`` the SQLite runner, ``queue.py`` procrastinate (PostgreSQL).
- ``app.py`` the FastAPI app (lifespan, middleware, offline docs); ``auth.py`` API keys; ``ratelimit.py`` token
  buckets.
- ``api/``: one router per resource (``runs.py``, ``samples.py``, ``gears.py``, ``calibrations.py``,
  ``predictions.py``, ``maps.py``, ``limit_cycles.py``, ``jobs.py``, ``schedules.py``, ``health.py``) with its
  models (``run_models.py`` those of runs); ``deps.py`` shared dependencies; ``types.py`` the generic page;
  ``conditions.py`` the condition field types; ``errors.py`` the error table and JSON bodies; ``_compute.py``
  the compute routes' store and cancellation; ``_multipart.py`` upload reception.
- ``web/``: the dashboard (``pages.py`` sign-in, static files and the area routers ``pages_runs.py``,
  ``pages_calibrations.py``, ``pages_jobs.py``, ``pages_gears.py``; ``render.py`` templates and the signed-in
  user; ``session.py`` sign-in and CSRF, ``templates/``, ``static/``).
- ``plots/`` the PNG/SVG pictures; ``cli/`` the ``shimmylab`` commands, one module per group.
"""
