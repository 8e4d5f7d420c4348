"""Rendering: a fast software preview (this module's ``preview``) and Mitsuba-based skin rendering."""
