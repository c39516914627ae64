"""ARAS: a VLM-based Advanced Rider Assistance System served over HTTP."""

__version__ = "0.1.0"
