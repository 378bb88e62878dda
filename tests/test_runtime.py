"""Process-level settings: the tuned allocator keeps large freed blocks for reuse."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

_FAULTS = textwrap.dedent(
    """
    import resource, sys, torch
    from treegen.runtime import tune_allocator
    if sys.argv[1] == "tuned":
        assert tune_allocator()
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


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc")
def test_tuned_allocator_reuses_a_freed_600_mib_block_without_page_faults():
    def faults(mode):
        res = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True)
        return int(res.stdout.strip())

    pages = (600 << 20) // 4096
    default, tuned = faults("default"), faults("tuned")
    # five more blocks: glibc maps and unmaps each one afresh by default; tuned, they reuse
    # the freed heap (a small allocation landing in it can push one block to fresh pages)
    assert default > 4 * pages, (default, tuned)
    assert tuned < 2 * pages, (default, tuned)
