"""Tuning: the paper's UDE-based 2-DOF PID design, margins, indices, the LMI of Theorem 1, classic rules.

Numerics only; imports only the model types of ``identification``.
"""
