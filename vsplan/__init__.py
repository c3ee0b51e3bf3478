"""vsplan: image-space path planning for robust visual servoing (Mezouar & Chaumette, ICRA 2000)."""

__version__ = "0.1.0"
