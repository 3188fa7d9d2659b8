"""Trainers, one runnable module per algorithm (``python -m trainers.qtable``), CleanRL-style."""
