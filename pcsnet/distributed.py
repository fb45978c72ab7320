"""One simplification handed to a Ray cluster: what the service does with its jobs when
``PCSNET_RAY_ADDRESS`` is set.

The task runs the same :func:`pcsnet.pipeline.simplify` on a cluster node; the points go
through Ray's object store and the :class:`~pcsnet.pipeline.Result` comes back. The model
path in the parameters must name the same file on every node (the shipped model does when
every node has the same install). The job store, the API and the progress stages stay
where they are: only the work moves.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from pcsnet.pipeline import Progress, Result, SimplifyParams, simplify

_LOCK = threading.Lock()
_TASKS: dict[str, Any] = {}


def _simplify_task(points: np.ndarray, params: SimplifyParams) -> Result:
    return simplify(points, params)


def simplify_on_ray(
    points: np.ndarray,
    params: SimplifyParams,
    address: str | None,
    progress: Progress | None = None,
) -> Result:
    """``simplify(points : (N, 3), params)`` run as a Ray task on the cluster at ``address``
    (``ray.init`` once per process, shared by every thread; an already connected Ray is
    used as it is). ``progress`` hears "infer" when the task is sent and "done" when its
    result is back. Errors raised by simplify (InputError, ParameterError...) are raised
    here as themselves."""
    from pcsnet.batch import connect

    with _LOCK:
        ray = connect(address)
        task = _TASKS.get("simplify")
        if task is None:
            task = _TASKS["simplify"] = ray.remote(num_cpus=1, max_retries=0)(_simplify_task)
    if progress is not None:
        progress("infer", 0.0)
    try:
        result = ray.get(task.remote(np.ascontiguousarray(points), params))
    except ray.exceptions.RayTaskError as err:  # the task's own error, as simplify raised it
        cause = getattr(err, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise
    if progress is not None:
        progress("done", 1.0)
    return result
