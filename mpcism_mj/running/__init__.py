"""Running a stack: build, loop, metrics, results and figures (the schedule is ``mpcism_mj.rates``)."""
