"""The model-sensor selection study (the paper's Figure 6) and its report.

Evaluates every (model, sensor set) pair on synthetic twin trips (PBH condition number, RMSE,
covariance growth), aggregates over drawn lifts, checks the paper's findings and recommends a pair.

May import physics, estimation and io; nothing imports it but the CLI.
"""
