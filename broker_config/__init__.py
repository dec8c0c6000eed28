"""The Zenoh JSON5 configs of dpmtl, installed as the package data ``agents.broker_config``."""
