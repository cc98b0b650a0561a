"""What every station kind shares: base classes and the 7-DoF arm machinery of Sec. 4.7."""
