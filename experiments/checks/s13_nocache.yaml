# Does the frozen-part cache change nothing but the time (make walltime)? s13 with its frozen parts run in
# every step, as written, instead of read from the cache: its test metrics must equal s13's.
extends: s13
frozen_cache: false
