"""Run-time analysis and design tools: Llewellyn absolute stability (4.20)-(4.30), tuning (4.31), transparency (4.33)-(4.37), impedance identification, run metrics."""
