"""The paper's modules, one file each (Figure 2's boxes)."""
