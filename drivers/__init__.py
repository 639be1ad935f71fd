"""Device contracts and their implementations (simulated and real)."""
