"""
Research on top of the core: the paper's four-bar study, the method comparison, the open
chain and its biorbd peer, the synthetic generators.
"""
