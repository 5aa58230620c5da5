"""Monte Carlo V&V: the ARC_TO / ARC_UNTIL_TO tests under dispersed terrain, slip, gyro and calibration,
run as Dask tasks (`vstb montecarlo`); dispersions are data (procedures/dispersions/*.toml)."""
