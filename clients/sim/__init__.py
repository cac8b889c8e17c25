"""Simulated phones in simulated buildings, with known truth.

Ground motions (``groundmotion``), nonlinear building response on OpenSees
(``building``), phone-on-furniture friction physics from seed Chapter 2
(``friction``), the accelerometer and clock model of seed Chapter 3
(``sensor``), and the scenario generator that ties them into a contract
folder (``scenario``).
"""
