"""Weak supervision: adapt a detector to a new cave with few hand labels (paper Sec. III-C.4).

- clvit.weak.project     the labelling project (frames + SQLite state; the API the review app uses)
- clvit.weak.phases      predict / train / evaluate a phase, and the loop that runs them in turn
- clvit.weak.confidence  the confidence score of a prediction, and thresholds that decide by it
- clvit.weak.expert      the simulated expert (`ExpertPolicy`) that judges against ground truth
- clvit.weak.report      where a project stands (`clvit weak status`)
- clvit.weak.export      the labelled frames as a dataset (`clvit weak export`)
- clvit.weak.formats     hand labels in and predictions out: CVAT, COCO, LabelMe
- clvit.weak.review      the browser app where a person decides and draws (`clvit review`)
"""

from .project import Frame, Prediction, Project

__all__ = ["Project", "Frame", "Prediction"]
