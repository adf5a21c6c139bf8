"""Services: the operations routes, jobs and the CLI share. They take a Session and a tenant, never a request."""
