"""Neural networks of vcrl, one file per concept."""
