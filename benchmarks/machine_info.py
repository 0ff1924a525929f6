"""One line that names the machine a benchmark ran on: CPU model, the cores this process may use, load."""

import os
import platform
from pathlib import Path


def describe() -> str:
    model = platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    for line in cpuinfo.read_text().splitlines() if cpuinfo.exists() else ():
        if line.startswith("model name"):
            model = line.split(":", 1)[1].strip()
            break
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:          # not on Linux
        cores = os.cpu_count() or 1
    return f"{model}, {cores} cores, load {os.getloadavg()[0]:.2f}"
