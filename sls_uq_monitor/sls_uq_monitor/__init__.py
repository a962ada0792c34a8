"""Distribution-propagation core, online uncertainty monitor, MCAP recorder, bag replay, offline
Monte Carlo comparison and the sls-uq command line."""

__version__ = "0.1.0"
