"""Synthetic data: towel states, scenes, rendering and sensor models, and the generator
(``python -m data.synthetic``)."""
