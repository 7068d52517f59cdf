"""Shipped profiles (data files); see ``daemon/profile.py`` for the format."""
