"""Evaluation against a synthetic world's truth, after the stages and outside them.

``evaluation.truth`` is the one reader of a world's truth.
"""
