"""Operating a lab: the campaign queue and its worker, schedules, the rig lock, notifications.

The names the worker and the runs it starts share, defined once: the environment variables
it sets for a run's processes, and the fields of the run status file a run's
:class:`hardware.runner.StatusSubscriber` writes and the worker's ``lmee queue status`` reads.
"""

#: the queue item a process runs for (``QUEUE#ID``): the live view's status, notifications
ITEM_ENV = "LMEE_QUEUE_ITEM"
#: the run status file a run writes (JSON, :data:`STATUS_FIELDS`)
STATUS_ENV = "LMEE_STATUS_FILE"
#: ``HOST:PORT``: each run serves the live view there (``lmee queue run --live``)
LIVE_ENV = "LMEE_LIVE"
#: who holds the rig lock (the worker), so the runs it starts may take it again
OWNER_ENV = "LMEE_RIG_LOCK_OWNER"

#: the run status file's fields
STATUS_FIELDS = ("pid", "run_id", "grasp_angle_deg", "step", "total", "op", "cycle", "suspended", "suspended_since",
                 "since", "state")
