"""How well a run followed the line: per course, and summed over a suite.

Definitions (the JSON field names are stable; docs/sim.md lists them):

- an intervention: the line unseen by the detector for more than `UNSEEN_LIMIT_S`, or the
  camera's point on the floor more than `CROSS_TRACK_LIMIT_M` from the main line in plan; the
  vehicle is then put back on the line where it left it, pointing along it, and goes on.
- cross-track and heading errors are the truth (from the course, not from the detector), at
  the camera's foot point on the floor, sampled at every frame; their mean and 95th percentile
  are of absolute values.
- lost: the navigation filter says the line is lost (frames, as a share of all frames).
- a recovery: the filter found the line again after losing it, without an intervention.
- a junction is passed on the right line when no intervention happens between 1 m before it
  and 4 m after it along the main line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UNSEEN_LIMIT_S = 5.0
CROSS_TRACK_LIMIT_M = 1.5
JUNCTION_WINDOW_M = (-1.0, 4.0)

FIELDS = (
    "metres_before_first_intervention",
    "interventions_per_100m",
    "cross_track_mean_m",
    "cross_track_p95_m",
    "heading_error_mean_deg",
    "heading_error_p95_deg",
    "lost_time_share",
    "recoveries",
    "junctions_right_line",
)


@dataclass
class CourseLog:
    """What one run recorded, frame by frame; `result()` turns it into the metrics."""

    length_m: float
    junction_s_m: list[float]
    cross_track_m: list[float] = field(default_factory=list)
    heading_error_deg: list[float] = field(default_factory=list)
    lost: list[bool] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    intervention_s_m: list[float] = field(default_factory=list)
    recoveries: int = 0
    distance_m: float = 0.0
    sim_seconds: float = 0.0
    finished: bool = False

    def frame(self, cross_track_m: float, heading_error_deg: float, lost: bool, latency_ms: float) -> None:
        if self.lost and self.lost[-1] and not lost:
            self.recoveries += 1
        self.cross_track_m.append(abs(cross_track_m))
        self.heading_error_deg.append(abs(heading_error_deg))
        self.lost.append(lost)
        self.latency_ms.append(latency_ms)

    def intervention(self, s_m: float) -> None:
        self.intervention_s_m.append(s_m)
        if self.lost:
            self.lost[-1] = False  # being put back is no recovery

    def result(self) -> dict:
        cross, heading = np.array(self.cross_track_m or [np.nan]), np.array(self.heading_error_deg or [np.nan])
        reached = [s for s in self.junction_s_m if s + JUNCTION_WINDOW_M[1] <= self.distance_m]
        right = [
            s
            for s in reached
            if not any(s + JUNCTION_WINDOW_M[0] <= i <= s + JUNCTION_WINDOW_M[1] for i in self.intervention_s_m)
        ]
        distance = max(self.distance_m, 1e-9)
        return {
            "metres_before_first_intervention": round(
                self.intervention_s_m[0] if self.intervention_s_m else self.distance_m, 2
            ),
            "interventions": len(self.intervention_s_m),
            "interventions_per_100m": round(100.0 * len(self.intervention_s_m) / distance, 3),
            "cross_track_mean_m": round(float(np.mean(cross)), 4),
            "cross_track_p95_m": round(float(np.percentile(cross, 95)), 4),
            "heading_error_mean_deg": round(float(np.mean(heading)), 3),
            "heading_error_p95_deg": round(float(np.percentile(heading, 95)), 3),
            "lost_time_share": round(float(np.mean(self.lost)) if self.lost else 0.0, 4),
            "recoveries": self.recoveries,
            "junctions": len(reached),
            "junctions_right_line": len(right),
            "distance_m": round(self.distance_m, 2),
            "finished": self.finished,
            "frames": len(self.lost),
            "sim_seconds": round(self.sim_seconds, 1),
            "latency_ms_mean": round(float(np.mean(self.latency_ms)), 2) if self.latency_ms else None,
            "_samples": (self.cross_track_m, self.heading_error_deg),
        }


def summarise(results: list[dict]) -> dict:
    """One detector's suite: interventions per 100 m over the whole distance, percentiles over
    every frame of every course, means of the per-course values otherwise."""
    if not results:
        return {}
    cross = np.concatenate([r["_samples"][0] for r in results if r["_samples"][0]] or [[np.nan]])
    heading = np.concatenate([r["_samples"][1] for r in results if r["_samples"][1]] or [[np.nan]])
    distance = sum(r["distance_m"] for r in results)
    interventions = sum(r["interventions"] for r in results)
    frames = sum(r["frames"] for r in results)
    return {
        "courses": len(results),
        "distance_m": round(distance, 2),
        "metres_before_first_intervention": round(
            float(np.mean([r["metres_before_first_intervention"] for r in results])), 2
        ),
        "interventions": interventions,
        "interventions_per_100m": round(100.0 * interventions / max(distance, 1e-9), 3),
        "cross_track_mean_m": round(float(np.mean(cross)), 4),
        "cross_track_p95_m": round(float(np.percentile(cross, 95)), 4),
        "heading_error_mean_deg": round(float(np.mean(heading)), 3),
        "heading_error_p95_deg": round(float(np.percentile(heading, 95)), 3),
        "lost_time_share": round(sum(r["lost_time_share"] * r["frames"] for r in results) / max(frames, 1), 4),
        "recoveries": sum(r["recoveries"] for r in results),
        "junctions": sum(r["junctions"] for r in results),
        "junctions_right_line": sum(r["junctions_right_line"] for r in results),
        "frames": frames,
    }


def public(result: dict) -> dict:
    """A result without its raw samples (for JSON)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


_TABLE_COLUMNS = (
    ("metres_before_first_intervention", "m to 1st", "{:.1f}"),
    ("interventions_per_100m", "interv/100m", "{:.2f}"),
    ("cross_track_mean_m", "xtrack m", "{:.3f}"),
    ("cross_track_p95_m", "xtrack p95", "{:.3f}"),
    ("heading_error_mean_deg", "head deg", "{:.1f}"),
    ("heading_error_p95_deg", "head p95", "{:.1f}"),
    ("lost_time_share", "lost", "{:.1%}"),
    ("recoveries", "recov", "{}"),
    ("junctions_right_line", "junct ok", "{}"),
)


def format_table(summaries: dict[str, dict]) -> str:
    """One row per detector, one column per metric (plain text, aligned)."""
    header = ["detector", "km"] + [title for _, title, _ in _TABLE_COLUMNS]
    rows = []
    for name, s in summaries.items():
        if not s:
            rows.append([name, "-"] + ["-"] * len(_TABLE_COLUMNS))
            continue
        cells = [fmt.format(s[key]) for key, _, fmt in _TABLE_COLUMNS]
        cells[-1] = f"{s['junctions_right_line']}/{s['junctions']}"
        rows.append([name, f"{s['distance_m'] / 1000:.2f}"] + cells)
    widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]

    def row(cells):  # the name left-aligned, numbers right-aligned
        return "  ".join(
            str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    return "\n".join(row(cells) for cells in [header] + rows)
