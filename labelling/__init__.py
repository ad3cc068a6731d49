"""The labelling page: people answer a human-oracle trial's queued pairs in a browser (`flora label serve`).

:mod:`labelling.app` is the web app (FastAPI) over a :class:`flora.preferences.label_queue.LabelQueue`;
:mod:`labelling.clips` renders and caches a queued segment's clip; :mod:`labelling.serve` binds it (loopback by
default) and prints the per-run token every request must carry.
"""
