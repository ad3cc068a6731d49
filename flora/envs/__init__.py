"""The six paper tasks behind one gymnasium-style interface (issue #2).

``registry.spec(name)`` is cheap (no MuJoCo import); ``registry.make(name, seed)`` builds the env.
"""
