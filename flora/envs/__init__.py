"""The six paper tasks behind one gymnasium-style interface.

``registry.spec(name)`` is cheap (no MuJoCo import); ``registry.make(name, seed)`` builds the env.
"""
