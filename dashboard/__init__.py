"""Streamlit-side helpers of the PPO Lab dashboard.

Pure helpers (``charts``, ``forms``, ``series``, ``theme``) import no Streamlit so they unit-test fast;
``state`` and ``widgets`` are the only modules that talk to Streamlit and to the run layer.
"""
