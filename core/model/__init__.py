"""The game as plain data: HCW dynamics, the shape and numbers of a game, and a Scenario turned into them."""
