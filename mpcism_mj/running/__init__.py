"""Running a stack: rates, build, loop, metrics, results and figures."""
