"""The SparseMAAC paper's environments (Rover-Tower, CTC, Grouped CTC) as PettingZoo envs."""
