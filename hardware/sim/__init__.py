"""Physical simulation backend: the arm, stage, plunger, v-block and load cell of chapter 4."""
