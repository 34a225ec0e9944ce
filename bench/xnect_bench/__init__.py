"""Benchmarks of xnect, beside the library and not in it (`xnect bench ...` is a thin entry).

- ``runtime``: the pipeline, people, MediaPipe on the same work, crowds, sessions through the
  real server, ``all``; ``stage3``: Stage III alone; ``native``: the paper's own networks;
  ``mediapipe_runner``: MediaPipe's own pipeline, run in its own venv.

Benchmarks take settings as the runtime does (``xnect.settings.Settings``, ``XNECT_*``) and
find the shared test data through ``--data`` or ``$XNECT_SHARED_DATA`` (default
``../shared/data`` from the working folder), never through this package's location.
"""
