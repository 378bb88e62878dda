"""Process-level settings: the tuned allocator keeps large freed blocks for reuse."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

_FAULTS = textwrap.dedent(
    """
    import resource, sys, torch
    from treegen.runtime import tune_allocator
    if sys.argv[1] == "tuned" and not tune_allocator():
        print("unsupported")  # not glibc
        sys.exit()
    def faults_of_a_fresh_block():
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        x = torch.empty(600 << 18)  # 600 MiB, above the 512 MiB the allocator kept before
        x.fill_(1.0)
        del x
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    faults_of_a_fresh_block()
    print(sum(faults_of_a_fresh_block() for _ in range(5)))
    """
)


def _huge_pages_always() -> bool:
    """Transparent huge pages on every allocation: faults come per 2 MiB, not per page."""
    try:
        mode = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except OSError:
        return False
    tunables = os.environ.get("GLIBC_TUNABLES", "")  # (glibc.malloc.hugetlb asks malloc for huge pages)
    return "[always]" in mode or os.environ.get("THP_MEM_ALLOC_ENABLE") == "1" or "malloc.hugetlb" in tunables


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc")
@pytest.mark.skipif(_huge_pages_always(), reason="page faults are counted per huge page here")
def test_tuned_allocator_reuses_a_freed_600_mib_block_without_page_faults():
    def faults(mode):
        res = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True)
        if res.stdout.strip() == "unsupported":
            pytest.skip("the C library is not glibc")
        return int(res.stdout.strip())

    pages = (600 << 20) // 4096
    default, tuned = faults("default"), faults("tuned")
    # five more blocks: glibc maps and unmaps each one afresh by default; tuned, they reuse
    # the freed heap (a small allocation landing in it can push one block to fresh pages)
    assert default > 4 * pages, (default, tuned)
    assert tuned < 2 * pages, (default, tuned)
