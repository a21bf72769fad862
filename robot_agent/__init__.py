"""One robot: the pure AS-Shield core (grid, abstraction, controller, barrier, shields, step)
and, in :mod:`robot_agent.process`, the OS process that runs it over Zenoh."""
