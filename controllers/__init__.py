"""Flight controllers behind one small interface (see controllers/base.py)."""
