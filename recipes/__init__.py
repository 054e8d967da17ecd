"""Runnable pipelines built only from the public API of `anysafe_trl`."""
