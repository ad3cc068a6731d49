"""Distribution at the edge: executors, Ray actors and tracking around the plain flora roles.

``orchestration/actors.py`` is the only module that calls ``ray.remote``.
"""
