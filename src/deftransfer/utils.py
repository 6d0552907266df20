"""Small process utilities shared by the workflows and the benchmark scripts."""

from __future__ import annotations

__all__ = ["peak_rss_mib"]


def peak_rss_mib() -> float:
    """This process's peak resident memory so far, in MiB (0.0 where the platform does not say).

    Examples
    --------
    >>> peak_rss_mib() > 0
    True
    """
    try:
        import resource
    except ImportError:  # pragma: no cover - Windows
        return 0.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
