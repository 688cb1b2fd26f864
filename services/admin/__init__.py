"""The admin service: versioned checkpoint DBs and calibrations, sessions view, metrics (`python -m services.admin`)."""
