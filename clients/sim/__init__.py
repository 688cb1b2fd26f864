"""The MuJoCo sim client: streams observations to the safeguard at 30 Hz and executes decisions."""
