"""Safety supervisor: Run, Warning, Brake, Safe-return (paper section 3.3); the only gate to the actuator."""
