"""Preference data: behaviour policies, frozen segment banks, and later the oracle and selectors.

Modules: ``policies`` (what acts while a bank is collected), ``bank`` (``SegmentBank``: per-step
arrays saved as one ``.npz``, segment/pair/transition sampling, ``collect_bank``).
"""
