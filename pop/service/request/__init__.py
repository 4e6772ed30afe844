"""The request path of both transports: parse, core, resample, results, A/B routing, scoring."""
