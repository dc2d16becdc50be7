# an empty file
# expect: : mission: required key is missing
