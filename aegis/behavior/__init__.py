"""Behavior policies and the built-in offline datasets they generate.

sac.py trains (train.py) one target-speed-conditioned agent per velocity task, or for tasks
whose spec names a gait search (Swimmer) gait.py finds tables of oscillator gaits by speed; a
few policies per task ship as package data (weights/) and build.py rolls them out on speed
schedules (schedules.py) with action noise into a DSRL-format dataset.

A bottom-layer package: it may import `aegis.data`, `aegis.envs`, `aegis.learner.budget` and the
helpers, nothing from `aegis.run` up.
"""
