# a mission file that is not UTF-8 text
# expect: :3: not UTF-8 text
mission: {name: ÿþ}
