"""fdir.service: the ground-segment runtime (Zenoh processes, diagnosis, storage, MCAP record
and replay) and the `fdir` command line."""
