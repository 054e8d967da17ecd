"""Runnable pipelines built only from the public API of :mod:`anysafe_trl`."""
