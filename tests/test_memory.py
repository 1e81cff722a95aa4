"""``keep_freed_memory``: freed blocks stay with the process for the next allocation (glibc's mallopt)."""

import subprocess
import sys

import pytest

# A 64 MB block allocated, touched and freed, then the resident size read: by default glibc serves so
# large a block by mmap and hands it back on free; once told to keep freed memory, it stays resident.
PROBE = """
import sys, numpy as np
from perfcap.config import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory() is True
page = 4096
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * page
a = np.ones(64 << 17)  # 64 MB of float64, every page touched
before = rss()
del a
print((before - rss()) >> 20)
"""


@pytest.mark.parametrize("mode, returned", [("default", lambda mb: mb >= 60), ("keep", lambda mb: mb <= 4)])
def test_freed_blocks_stay_resident_once_asked(mode, returned):
    mb = int(subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True).stdout)
    assert returned(mb), f"{mode}: {mb} MB handed back to the system on free"
