"""perfcap: machine-learning performance capture for animation pipelines.

Stages: ``perfcap.body`` (robust marker solving), ``perfcap.face`` (facial capture),
``perfcap.speech`` (audio to face). Shared core: ``perfcap.anim``.
"""

__version__ = "0.1.0"
