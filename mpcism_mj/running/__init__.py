"""Running a stack: build, loop, metrics, results and figures (the schedule: ``rates``)."""
