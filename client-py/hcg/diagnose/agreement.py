"""The agreement table of two sets of poses (a policy's against its expert's), shared by the
closed-loop imitation gap and the label fit."""

from __future__ import annotations

import numpy as np

BINS = ((0, 3), (3, 6), (6, 10**6))  # plan steps the expert still had to go


def agreement_rows(policy: np.ndarray, expert: np.ndarray, to_go: np.ndarray) -> list[dict]:
    """Poses (N, 6) of the policy against the expert's, translation and rotation apart, by
    ``BINS`` of plan steps left: median sizes, their ratio and the cosine between them."""
    rows = []
    for part, cols in (("translation (m)", slice(0, 3)), ("rotation (rad)", slice(3, 6))):
        a, e = policy[:, cols], expert[:, cols]
        na, ne = np.linalg.norm(a, axis=1), np.linalg.norm(e, axis=1)
        for lo, hi in BINS:
            m = (to_go > lo) & (to_go <= hi) & (ne > 1e-4)
            if not m.any():
                continue
            cos = (a[m] * e[m]).sum(1) / np.maximum(na[m] * ne[m], 1e-12)
            rows.append(
                {
                    "part": part,
                    "steps_to_go": f"{lo + 1}-{hi}" if hi < 10**6 else f"> {lo}",
                    "n": int(m.sum()),
                    "expert": float(np.median(ne[m])),
                    "policy": float(np.median(na[m])),
                    "ratio": float(np.median(na[m] / ne[m])),
                    "cos": float(np.median(cos)),
                }
            )
    return rows


def format_rows(rows: list[dict], first: str | None = None, label: str = "expert") -> list[str]:
    """``agreement_rows``' rows as aligned lines (``first``: an extra leading column)."""
    head = ("part", "plan steps left", "n", label, "policy", "ratio", "cos")
    lead = f"{first:<7} " if first else ""
    lines = [lead + "{:<16} {:>15} {:>6} {:>7} {:>7} {:>6} {:>5}".format(*head)]
    for r in rows:
        lead = f"{r[first]:<7} " if first else ""
        lines.append(
            lead + f"{r['part']:<16} {r['steps_to_go']:>15} {r['n']:>6} {r['expert']:>7.3f} "
            f"{r['policy']:>7.3f} {r['ratio']:>6.2f} {r['cos']:>5.2f}"
        )
    return lines
