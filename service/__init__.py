"""anatomap service: the FastAPI app, job store, workers, SSE and MCAP logs.

It imports :mod:`anatomap.planner` and :mod:`anatomap.pipeline`; the command line
(:mod:`anatomap.cli`) is the composition root above it.

Run it with ``anatomap serve [--host 127.0.0.1] [--port 8000] [--data DIR]``; settings
come from ``ANATOMAP_*`` environment variables (:class:`anatomap.service.settings.Settings`) and are
built in :func:`anatomap.service.app.create_app`, never at import time.

How a job travels
-----------------
1. ``POST /jobs`` validates the request against the scenario and the server's limits
   (404 / 422) on the event loop and hands it to the job writer
   (:mod:`anatomap.service.jobwriter`, one thread), which for every submission waiting
   checks the queue limit (429), writes ``queued`` to ``<data>/jobs/<id>/events.jsonl``
   and inserts the row, all in one SQLite commit for the batch; only once an ``fdatasync``
   of the WAL file that began after that commit has returned, the 202.
2. The dispatcher (one asyncio task) claims queued jobs, at most ``workers`` at a time,
   appends ``running`` and submits :func:`anatomap.service.worker.run_job` to a process pool
   (spawned workers that die with the server) or to a Dask cluster
   (``ANATOMAP_SCHEDULER``; the data folder must be shared with the Dask workers).
3. The worker runs the episode; after each iteration it appends an ``iteration`` event
   and writes the iteration into the job's MCAP log (chunk closed and flushed, readable
   length published; neither is fsync'd per iteration — a crashed job's next attempt
   supersedes them — only the finished log and the terminal state are), and polls the
   ``cancel`` flag and its attempt number.
4. The outcome comes back to the dispatcher, which appends the terminal state event
   (fsync'd) and then records it in SQLite, in the job writer's next batch commit.
   ``GET /jobs/{id}/events`` tails the event log (ids are line numbers, so
   ``Last-Event-ID`` resumes and finished jobs replay).

Durability: on start-up :func:`anatomap.service.dispatcher.recover` repairs torn event-log lines and
settles every job the database still calls ``running``: its log's terminal event wins; else
it is re-queued (up to ``ANATOMAP_MAX_ATTEMPTS`` runs) or failed with the reason. A graceful
shutdown (SIGTERM) re-queues running jobs without spending an attempt.
"""
