"""The trip-log format, defined once: what a lift's drive logs on every trip.

``channels`` (the channels: units, required, plausible ranges) < ``triplog`` (a log in memory: its
metadata, its columns, the error every check raises) < ``validation`` (what a log must be: every
problem at once, within the reader's size limits) < ``codecs`` (Parquet, CSV and JSON, read and
written atomically); ``schema`` (the published JSON Schema, generated from channels and the
metadata model).

May import ``liftcore.files`` only; imported by every layer above it.
"""
