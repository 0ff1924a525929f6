"""The paper's experiments: protocol (Experiments I-IV), simulating them, sensor models."""
