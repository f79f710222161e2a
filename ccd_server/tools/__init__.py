"""Offline tools on top of every layer: the offline map build, kernel warm-up, figures and the demo."""
