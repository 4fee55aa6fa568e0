"""The shipped TOML files, installed as the package ``kns_config``: example daemon
configurations here, simulated flights in ``scenarios/``, FusionConfig presets in
``imu_profiles/``. Code finds them with :func:`kns_service.configschema.shipped_dir`."""
