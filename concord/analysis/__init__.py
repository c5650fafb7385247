"""Reading runs: metrics (RMSE, arrivals), series, MCAP into arrays, re-simulation, the theory's figures."""
