"""The model-sensor selection study (the paper's Figure 6) and its report.

``condition`` (what the synthetic trips come from) -> ``evaluate`` (one pair: PBH condition number,
RMSE, covariance indicators, verdict) -> ``aggregate`` (over drawn lifts) -> ``recommend`` and
``findings`` (the paper's conclusions, one unit each) -> ``run`` (running, resuming, writing) ->
``report`` (Jinja2 templates in ``templates/``). ``records`` holds the typed records they pass;
``selection`` names the public pieces in one place.

May import physics, estimation and io; nothing imports it but the CLI.
"""
