"""glibc's malloc settings (observenet.malloc): ObserveNet's forward stops faulting in fresh pages."""

import subprocess
import sys
import textwrap

import pytest

from observenet import malloc

GLIBC = sys.platform.startswith("linux") and malloc.malloc_trim() is not None


def test_bad_thresholds_are_refused_naming_both():
    with pytest.raises(ValueError, match="mmap_threshold_bytes.*trim_threshold_bytes"):
        malloc.keep_freed_memory(mmap_threshold_bytes=64 << 20)
    with pytest.raises(ValueError, match="trim_threshold_bytes"):
        malloc.keep_freed_memory(trim_threshold_bytes=-1)


@pytest.mark.skipif(not GLIBC, reason="glibc only")
@pytest.mark.slow
def test_forward_passes_fault_in_no_fresh_pages_once_freed_memory_is_kept():
    # in its own process: the setting is process-wide, and a fresh heap is what a driver starts from
    code = textwrap.dedent("""
        import resource, torch
        from observenet import malloc
        from observenet.model.system import ObserveNetModule
        assert malloc.keep_freed_memory()
        torch.set_num_threads(1)
        net = ObserveNetModule(horizon_s=5.0).eval()
        g = (torch.rand(1, 5, 128, 128) < 0.012).float()
        args = (g, torch.zeros(1, 128, 128), torch.randn(1, 5, 4), (torch.rand(1, 10, 128, 128) < 0.012).float())
        with torch.inference_mode():
            for _ in range(10):  # the heap grows to its working size
                net(*args)
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(30):
                net(*args)
            print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 30)
    """)
    # Without the setting the faults depend on the heap's layout: 0, 446, 812 and 96 per forward
    # in four processes here. Two processes, then, so that a setting without effect shows.
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        assert float(out.stdout.split()[-1]) < 50
