"""pcsnet.allocator: large blocks from the heap once the CLI has set it, the same outputs."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")

# mmapped bytes (glibc's mallinfo2().hblkhd) while a 64 MiB array is alive
PROBE = textwrap.dedent(
    """
    import ctypes, sys
    import numpy as np
    from pcsnet.allocator import keep_freed_memory

    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
            "uordblks", "fordblks", "keepcost")]

    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = Info
    if sys.argv[1] == "tuned":
        assert keep_freed_memory()
    a = np.ones(8 << 20)
    print(libc.mallinfo2().hblkhd)
    """
)


def _mmapped(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], cwd=ROOT, capture_output=True, text=True, check=True
    )
    return int(out.stdout.strip())


def test_large_blocks_come_from_the_heap_once_set():
    pytest.importorskip("ctypes")
    assert _mmapped("plain") >= 64 << 20
    assert _mmapped("tuned") < 64 << 20


def test_the_output_is_the_same_with_and_without(tmp_path):
    script = textwrap.dedent(
        """
        import sys
        import numpy as np
        from pcsnet.allocator import keep_freed_memory
        from pcsnet.pipeline import SimplifyParams, simplify

        if sys.argv[1] == "tuned":
            assert keep_freed_memory()
        rng = np.random.default_rng(0)
        p = rng.normal(size=(60000, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        r = simplify(p + rng.normal(0, 0.003, p.shape), SimplifyParams(points=3000, threads=1))
        np.save(sys.argv[2], r.points)
        """
    )
    for mode in ("plain", "tuned"):
        subprocess.run(
            [sys.executable, "-c", script, mode, str(tmp_path / f"{mode}.npy")],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
    plain, tuned = np.load(tmp_path / "plain.npy"), np.load(tmp_path / "tuned.npy")
    assert plain.shape == (3000, 3)
    np.testing.assert_array_equal(plain, tuned)
