"""Closed-loop caveline following: a simulated vehicle steers by clvit's navigation signal.

course.py    the cave passage and its caveline, from (seed, length)
vehicle.py   a hovering vehicle in plan with first-order response and a current
render.py    the bow camera's view (perspective projection of the 3-D scene)
metrics.py   how far it followed the line: interventions, errors, junctions
pictures.py  top-down plot and annotated video
run.py       the loop (`run_course`) and the suite of courses x detectors (`run_suite`)

>>> from clvit.sim import make_course, make_detector, run_course
>>> result, track = run_course(make_course(0, 10.0), make_detector("oracle"))  # doctest: +SKIP
"""

from .course import Course, make_course
from .run import SimParams, default_camera, make_detector, run_course, run_suite

__all__ = ["Course", "SimParams", "default_camera", "make_course", "make_detector", "run_course", "run_suite"]
