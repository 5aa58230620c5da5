"""MSL mobility flight software as a pure model: commands, arc math, estimation, fault protection. No I/O."""
