"""Who is calling: ``session`` (the dashboard's signed session cookie, its CSRF token and origin
checks) < ``keys`` (an API key or bearer token verified against the tenants' keys, with a cache and
a brute-force limiter; or, for the dashboard's downloads, the session). Below the API's routes and
the dashboard's pages, which both authenticate here."""
