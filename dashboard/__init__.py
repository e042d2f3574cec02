"""Streamlit-side helpers of the PPO Lab dashboard (ppo_core never imports this package).

Pure helpers, no Streamlit, unit-tested fast: ``charts`` (figures, downsampling, smoothing, bands),
``series`` (incremental per-run curves), ``forms`` (the hyperparameter form planned from field_specs),
``theme`` (colours, badges, number formats), ``uploads``, ``catalog`` and ``replaying`` (checkpoint files,
rendering and evaluation with caches). Streamlit side: ``state`` (the cached run manager, the selected run,
session caches), ``widgets`` (page chrome, pickers, the form's widgets), ``home`` (the Home page body) and
``live_controls`` (stop / resume / fork / live changes).
"""
