"""Weak supervision: adapt a detector to a new cave with few hand labels (paper Sec. III-C.4).

- clvit.weak.project  the labelling project (frames + SQLite state; the API the review app uses)
- clvit.weak.loop     predict / train / sort / annotate / run, one phase after another
- clvit.weak.oracle   the simulated expert that judges predictions against ground truth
"""

from .project import Frame, Prediction, Project

__all__ = ["Project", "Frame", "Prediction"]
