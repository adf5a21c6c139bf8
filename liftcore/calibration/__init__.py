"""Each installation's own twin, from its commissioning trips (the paper's section 4.3), and the twin
in service.

``commissioning`` (what a commissioning trip must carry: light, no twin, what an upload checks)
< ``twin_file`` (the installation's twin as a file) < ``preparation`` (a trip made ready for the
fits) < ``fits`` (least squares: mu_eq per segment, the drive, the voltage; the method) <
``calibrate`` (the flow and its verdict); ``load_estimate`` (a trip's load from the holding
torque), ``whatif`` (a maintenance action's predicted effect) and ``service_trip`` (a service
trip against the installation's twin) read the twin file. Synthetic commissioning trips are
``liftcore.physics.commissioning_trips`` (below: the drawn lifts commission with them).

May import physics, estimation, monitoring and trip; imported by analysis, the CLI and the service.
"""
