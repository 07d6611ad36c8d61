"""Host memory of this process (Linux ``/proc/self``): resident set size now, its peak, and a reset of the peak.

``reset_peak()`` writes 5 to ``/proc/self/clear_refs`` (the kernel then restarts ``VmHWM`` from the current RSS),
so a peak can be measured around one phase of a long-lived process (the init benchmark and its memory test).
"""
from __future__ import annotations


def _status(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field} (not Linux?)")


def rss_bytes() -> int:
    """Resident set size now (bytes)."""
    return _status("VmRSS")


def peak_rss_bytes() -> int:
    """Peak resident set size since the process started or since ``reset_peak`` (bytes)."""
    return _status("VmHWM")


def reset_peak() -> None:
    """Restart the peak from the current RSS."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
