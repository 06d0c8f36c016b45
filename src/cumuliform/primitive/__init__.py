"""The physical particle fluid simulation that makes the 3D cloud primitive set (paper section 4)."""
