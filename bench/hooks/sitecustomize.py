"""Fault injection for tests/test_faults.py and bench/faults.py. Python imports this file at
start-up when its folder is on PYTHONPATH; it does nothing unless PCSNET_FAULT names faults
(comma-separated):

- ``job_crash:K``  the network run of a batch of K patches raises (a crash inside a job)
- ``job_kill:K``   the same run SIGKILLs the process (the server dies in the middle of a job)
- ``job_sleep:K:S`` the same run first sleeps S seconds (a slow job, to hold a worker)
- ``result_kill``  a job's result file is half written, then the process is SIGKILLed
- ``upload_kill``  an upload is half copied into the data dir, then the process is SIGKILLed
- ``disk_full:B``  each file written under PCSNET_DATA_DIR takes at most B bytes, then
                   ENOSPC (a disk with B bytes free, where SQLite's own writes still succeed)
"""

from __future__ import annotations

import os


def _kill_self() -> None:
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


def _patch_model_run(k: int, action) -> None:
    from pcsnet import runtime

    run = runtime.run_lanes  # the pipeline's inference of all K patches of a request

    def faulty_run(model, patches, *args, **kwargs):
        if len(patches) == k:
            action()
        return run(model, patches, *args, **kwargs)

    runtime.run_lanes = faulty_run


def _sleep(seconds: float):
    import time

    return lambda: time.sleep(seconds)


def _crash() -> None:
    raise RuntimeError("injected fault in the network run")


def _result_kill() -> None:
    from pcsnet import io as pio

    atomic_write = pio._atomic_write

    def half_then_die(path, encode):
        if not path.name.startswith("result."):
            return atomic_write(path, encode)
        import io

        buf = io.BytesIO()
        encode(buf)
        data = buf.getvalue()
        with open(path.with_name(f".{path.name}.fault.tmp"), "wb") as fh:
            fh.write(data[: len(data) // 2])
            fh.flush()
            os.fsync(fh.fileno())
        _kill_self()

    pio._atomic_write = half_then_die


def _upload_kill() -> None:
    from service import uploads

    async def half_then_die(upload, dest, max_bytes):
        chunk = await upload.read(max(1, uploads.CHUNK // 2))
        with open(dest.with_name(f".{dest.name}.fault.part"), "xb") as fh:
            fh.write(chunk)
            fh.flush()
            os.fsync(fh.fileno())
        _kill_self()

    uploads.save_upload = half_then_die  # the routes import it after this runs


def _disk_full(free: int) -> None:
    import builtins
    import errno
    import io

    root = os.path.realpath(os.environ["PCSNET_DATA_DIR"]) + os.sep
    real_open, real_fdopen = io.open, os.fdopen

    class Limited:
        """A writable file that refuses to grow past ``free`` bytes."""

        def __init__(self, fh) -> None:
            self._fh, self._written = fh, 0

        def write(self, data):
            n = data.nbytes if isinstance(data, memoryview) else len(data)
            if self._written + n > free:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self._written += n
            return self._fh.write(data)

        def __getattr__(self, name):
            return getattr(self._fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc) -> None:
            self._fh.close()

    def under_root(path) -> bool:
        try:
            return os.path.realpath(path).startswith(root)
        except (TypeError, ValueError):
            return False

    def writing(mode: str) -> bool:
        return any(c in mode for c in "wxa+")

    def limited_open(file, mode="r", *args, **kwargs):
        fh = real_open(file, mode, *args, **kwargs)
        if writing(mode) and not isinstance(file, int) and under_root(file):
            return Limited(fh)
        return fh

    def limited_fdopen(fd, mode="r", *args, **kwargs):
        fh = real_fdopen(fd, mode, *args, **kwargs)
        if writing(mode) and under_root(f"/proc/self/fd/{fd}"):
            return Limited(fh)
        return fh

    builtins.open = io.open = limited_open
    os.fdopen = limited_fdopen


def _install(spec: str) -> None:
    name, _, arg = spec.partition(":")
    if name == "job_sleep":
        k, _, seconds = arg.partition(":")
        _patch_model_run(int(k), _sleep(float(seconds)))
    elif name == "job_crash":
        _patch_model_run(int(arg), _crash)
    elif name == "job_kill":
        _patch_model_run(int(arg), _kill_self)
    elif name == "result_kill":
        _result_kill()
    elif name == "upload_kill":
        _upload_kill()
    elif name == "disk_full":
        _disk_full(int(arg))
    else:
        raise SystemExit(f"unknown PCSNET_FAULT {spec!r}")


for _spec in filter(None, os.environ.get("PCSNET_FAULT", "").split(",")):
    _install(_spec)
