"""The goalreach processes: one package per service, plus the command line and the launcher."""
