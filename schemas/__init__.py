"""Schemas and spec formats, defined once and imported everywhere.

This package imports nothing else of ours: it is the contract between stages.
"""
