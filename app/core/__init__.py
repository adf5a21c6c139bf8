"""What every part of the service stands on: ``settings`` (every LIFTMON_* variable, typed) < ``db``
(engines, sessions, the SQLite write lock, retries); ``logs`` (one logging configuration, text or
JSON lines) and ``errors`` (the service's errors and their HTTP statuses). Imports nothing of app
above it."""
