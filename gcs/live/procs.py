"""Child processes of `demo`, the live benches and the tests: `rover_common.procs` (the one
subprocess wrapper), under the name the live tools import it by."""
from rover_common.procs import ENTRY, Child, Children, command  # noqa: F401
