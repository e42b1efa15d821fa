"""Tested building blocks of the learners: returns (Retrace, V-trace), losses (SVG(0),
KL between fixed-σ Gaussians), trajectory replay and target networks."""
