"""Gray-box system identification of the RC dynamic model (thesis chapter 4).

`preprocess` cleans a pose log, `core` is the pure identification engine (also used by
`gcs.diagnose`), `report` scores and plots, `cli` is `rover-gcs sysid`, `bench` is
`rover-gcs bench sysid`.
"""
