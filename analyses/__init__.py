"""Analyses: plain functions over run folders and skills, shared by the app, the CLI and reports."""
