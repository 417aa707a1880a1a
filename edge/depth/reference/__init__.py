"""The depth maths written plainly: the oracles the fast paths are tested against and the
baselines `arborseg bench hha` / `arborseg bench cleanup` measure them against."""
