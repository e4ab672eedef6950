"""Edges to hardware and simulators: MAVLink, simulated vehicles, Pozyx UWB."""
