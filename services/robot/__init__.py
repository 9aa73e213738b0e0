"""The simulated 6000 kg skid-steered robot with four hydraulic in-wheel drives (BRIEF section 7)."""
