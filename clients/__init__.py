"""Programs that play the phones' side: the simulator and the replay client."""
