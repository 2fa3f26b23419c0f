"""UFL forms of femvesicle: free energy and one weak form per split step (read beside the paper)."""
