"""Shipped models: each has a generated ``<name>_kernels.py`` and a hand-written ``<name>.py``
with ``model(**params) -> Model`` and its coordinate helpers."""
