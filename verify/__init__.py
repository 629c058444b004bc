"""verify: hypothesis strategies, the filters' laws, the interval certificate.

Planned (issue 5); nothing is implemented here yet.
"""
