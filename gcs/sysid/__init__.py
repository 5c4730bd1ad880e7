"""Gray-box system identification of the RC dynamic model (thesis chapter 4).

`preprocess` cleans a pose log, `core` fits the nominal model by multiple shooting on the
shared identification layer `gcs.ident` (which `gcs.diagnose` uses too), `report` scores and
plots, `cli` is `rover-gcs sysid`, `bench` is `rover-gcs bench sysid`.
"""
