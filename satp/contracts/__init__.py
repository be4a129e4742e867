"""Contracts between stages: where things live and what they are called.

Nothing in here imports a stage, a model or a pipeline; everything else may
import from here.
"""
