"""Statistics over the seeds of one experiment row: mean, sample std, 95 % t-interval."""
from __future__ import annotations

import math
import statistics
from collections.abc import Iterable

# Student's t at 97.5 % by degrees of freedom (n − 1); beyond the table, the normal 1.96.
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def mean_std(values: Iterable[float]) -> tuple[float, float | None]:
    """Mean and sample std (ddof = 1) of at least one value; std None for one value."""
    values = list(values)
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else None


def mean_ci(values: Iterable[float]) -> tuple[float, float | None]:
    """Mean and the half-width of its 95 % t-interval (sample std, ddof = 1); None for n < 2."""
    values = list(values)
    mean, sd = mean_std(values)
    if sd is None:
        return mean, None
    return mean, T95.get(len(values) - 1, 1.96) * sd / math.sqrt(len(values))
