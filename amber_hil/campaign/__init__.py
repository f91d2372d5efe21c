"""The robustness campaign: one table of disturbed walks, unified and sequential side by side.

`cases` names the cases (each a change of the simulated robot as built, or of the run, from the
realistic plant), `runner` walks one case over CAN in lockstep and reduces the run's summary to the
table's numbers, `search` finds the largest push or mass error a controller survives (bisection),
`executors` runs the walks in parallel processes here or on a Dask cluster, `campaign` schedules
table and searches over an executor, `report` prints the table and writes docs/robustness.md.
The cases never touch the controller's model: every disturbance is the plant's (docs/robustness.md).
"""
