"""Durable background jobs: the ``jobs`` table is the record; huey only carries job ids."""
