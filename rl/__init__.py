"""rl: TD3, exploration (PSN, RND), learning from the filter, baselines, experiments.

Planned; nothing is implemented here yet.
"""
