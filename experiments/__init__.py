"""One script per experiment; each takes --preset {tiny,default,paper} and --out DIR."""
