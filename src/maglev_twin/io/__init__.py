"""Inputs and outputs: scenario and sweep formats, files, recordings, figures."""
