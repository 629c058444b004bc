"""envs: the paper's clustered dynamic environment, its vector form, the filter wrapper.

Planned (issue 4); nothing is implemented here yet.
"""
