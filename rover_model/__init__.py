"""The RC rover model: vehicle parameters, dynamics (thesis eq. 3.8 and 2.12), the unmodelled
effects catalogue and the linear RC maps (eq. 3.6/3.7).

A pure core: numpy only, no transports, clocks or YAML at import (profiles are loaded through
`rover_common.config`). `sitl_rover`, `filters`, `gcs` and the benches all integrate the model
through this package.
"""
