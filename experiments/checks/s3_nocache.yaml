# Does the frozen-part cache change nothing but the time (make walltime)? s3 with its frozen parts run in
# every step, as written, instead of read from the cache: its test metrics must equal s3's.
extends: s3
frozen_cache: false
