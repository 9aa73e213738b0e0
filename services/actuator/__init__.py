"""The actuator layer (paper section 3): SCG-trained DNN feedforward maps and the robust adaptive law."""
