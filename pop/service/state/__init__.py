"""What the service keeps between requests: the track cache, registered maps, the A/B tallies."""
