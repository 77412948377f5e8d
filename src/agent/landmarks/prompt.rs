//! The extractor's few-shot prompts: the 10 sets of worked examples, the prompt text, and
//! which set an instruction gets.

/// One worked example: an instruction and the landmarks a person extracted from it.
#[derive(Clone, Copy, Debug)]
pub struct FewShotExample {
    pub instruction: &'static str,
    pub landmarks: &'static [&'static str],
}

const fn ex(instruction: &'static str, landmarks: &'static [&'static str]) -> FewShotExample {
    FewShotExample {
        instruction,
        landmarks,
    }
}

/// The 10 prompt sets of 3 worked examples, written for this project (Manhattan-style routes;
/// businesses, buildings and street furniture count as landmarks, street structure such as
/// lights, intersections and blocks does not).
pub const PROMPT_SETS: [[FewShotExample; 3]; 10] = [
    [
        ex("Go straight to the light and turn left. Pass a Duane Reade on your right and continue through two more lights. Turn right at the intersection with Luigi's Pizza on the corner. Stop next to the mailbox in front of the post office.",
            &["Duane Reade", "Luigi's Pizza", "mailbox", "post office"]),
        ex("Turn around and head to the end of the block. Make a left and walk past the playground on your left. Stop when you reach the bus shelter just before the next light.",
            &["playground", "bus shelter"]),
        ex("Walk forward through three intersections and make a right at the fourth. Stop halfway down the block.",
            &[]),
    ],
    [
        ex("Head toward the scaffolding and turn right at the first light. Continue past Chase Bank and the Citi Bike dock on the left. At the next intersection turn left, and stop in front of the Thai restaurant.",
            &["scaffolding", "Chase Bank", "Citi Bike dock", "Thai restaurant"]),
        ex("Go straight until you see a parking garage on your right, then turn left at the light. Stop just past the hydrant.",
            &["parking garage", "hydrant"]),
        ex("Turn right at the first intersection. Go through the next light, passing Best Buy on the corner, and stop at the entrance of the subway station.",
            &["Best Buy", "subway station"]),
    ],
    [
        ex("With the church behind you, walk to the light and turn left. Continue two blocks and turn right where Dunkin' is on the corner. Stop across from the dry cleaner.",
            &["church", "Dunkin'", "dry cleaner"]),
        ex("Move forward to the T-intersection and turn right. Go straight through four lights and stop at the end of the block.",
            &[]),
        ex("Follow the road under the bridge and turn left at the next light. Walk past the gas station and stop by the yellow fire hydrant on your right.",
            &["bridge", "gas station", "yellow fire hydrant"]),
    ],
    [
        ex("Go to the intersection with Whole Foods on the far right corner and make a left. Pass the newsstand on your left, then turn right at the light. Stop in front of the Bank of America ATM.",
            &["Whole Foods", "newsstand", "Bank of America ATM"]),
        ex("Walk ahead until the street ends and turn left. At the second light, with Le Pain Quotidien on the left, turn right. Stop next to the bench.",
            &["Le Pain Quotidien", "bench"]),
        ex("Turn left at the light in front of you. Go straight past the school on the right and the basketball court on the left. Stop when the hotel is on your right.",
            &["school", "basketball court", "hotel"]),
    ],
    [
        ex("Head down the block and turn right at the first light. Keep going past the construction site and turn left when you see the CVS. Stop in front of the laundromat.",
            &["construction site", "CVS", "laundromat"]),
        ex("Go straight through the next light. At the following intersection, turn left and walk half a block. Stop there.",
            &[]),
        ex("Proceed to the light with Shake Shack on your left and turn right. Walk under the green awning and stop at the flower shop.",
            &["Shake Shack", "green awning", "flower shop"]),
    ],
    [
        ex("Start with the museum on your left and go straight. Turn left at the second light. Pass the food truck and stop at the corner with the pharmacy.",
            &["museum", "food truck", "pharmacy"]),
        ex("Walk to the end of the street and make a right. At the light with TD Bank, make a left. Stop just after the bus stop.",
            &["TD Bank", "bus stop"]),
        ex("Turn right and go through two intersections. Turn left at the third and stop in the middle of the block with the large glass building on your right.",
            &["large glass building"]),
    ],
    [
        ex("Go forward and turn left at the light where the Gap store is. Pass the fountain in the plaza and turn right at the next intersection. Stop at the taxi stand.",
            &["Gap store", "fountain", "plaza", "taxi stand"]),
        ex("Head straight for three blocks, then turn right. Walk about ten steps and stop.",
            &[]),
        ex("Turn around and go to the light. Make a right at the corner with the deli and continue past the police station. Stop at the intersection with Sephora ahead.",
            &["deli", "police station", "Sephora"]),
    ],
    [
        ex("Continue straight past the hospital entrance and turn right at the light. Go past Pret A Manger and turn left at the next corner. Stop next to the red phone booth.",
            &["hospital entrance", "Pret A Manger", "red phone booth"]),
        ex("Walk forward with the river on your right until the light, then turn left. Stop in front of the parking lot.",
            &["river", "parking lot"]),
        ex("Make a left at the intersection ahead. Go through the light, passing a small garden on your right, and stop before the Verizon store.",
            &["small garden", "Verizon store"]),
    ],
    [
        ex("Go straight and take the second right. You will pass Trader Joe's on your left. At the light with the scaffolding, turn left and stop by the trash cans outside the bakery.",
            &["Trader Joe's", "scaffolding", "trash cans", "bakery"]),
        ex("Turn left at the first light, then right at the next one. Stop a few steps after the intersection.",
            &[]),
        ex("Head to the light and turn right onto the avenue. Pass the movie theater and stop across from the Apple Store.",
            &["movie theater", "Apple Store"]),
    ],
    [
        ex("Walk toward the clock tower and make a left at the light. Go past the Chinese restaurant and the hardware store. Turn right at the end of the block and stop at the bus stop.",
            &["clock tower", "Chinese restaurant", "hardware store", "bus stop"]),
        ex("Go ahead until you pass under the elevated train tracks, then turn right at the light. Stop in front of the Rite Aid.",
            &["elevated train tracks", "Rite Aid"]),
        ex("Turn right at the intersection. Continue straight past two lights and stop in the middle of the next block.",
            &[]),
    ],
];

/// Bump when the prompt text or format changes: it is part of every cache key.
pub const PROMPT_FORMAT_VERSION: u32 = 1;

/// Default generation budget: enough for about eight landmarks on one line.
pub const DEFAULT_MAX_TOKENS: usize = 40;

fn format_answer(landmarks: &[&str]) -> String {
    format!("Landmarks:{}", answer_text(landmarks))
}

/// What follows "Landmarks:" in an answer: " a; b; c", or " none".
pub fn answer_text<S: AsRef<str>>(landmarks: &[S]) -> String {
    if landmarks.is_empty() {
        " none".to_string()
    } else {
        let names: Vec<&str> = landmarks.iter().map(|l| l.as_ref()).collect();
        format!(" {}", names.join("; "))
    }
}

/// The prompt "set" of an extractor whose LLM carries a trained landmark adapter: no worked
/// examples, only [`TRAINED_PROMPT_HEADER`] before the query.
pub const TRAINED_PROMPT: usize = PROMPT_SETS.len();

/// The whole prefix of the trained prompt (the adapter learned the task; the header only
/// names it).
pub const TRAINED_PROMPT_HEADER: &str = "List the landmarks named in the navigation instruction.\n";

/// The few-shot part of prompt set `set`: its three worked examples ([`TRAINED_PROMPT`]: the
/// trained prompt's header).
pub fn prompt_prefix(set: usize) -> String {
    if set == TRAINED_PROMPT {
        return TRAINED_PROMPT_HEADER.to_string();
    }
    let mut p = String::new();
    for e in &PROMPT_SETS[set % PROMPT_SETS.len()] {
        p.push_str(&format!(
            "Instruction: {}\n{}\n\n",
            e.instruction,
            format_answer(e.landmarks)
        ));
    }
    p
}

/// The query part: the instruction to extract from, the answer label last.
pub fn prompt_query(instruction: &str) -> String {
    let one_line = instruction.split_whitespace().collect::<Vec<_>>().join(" ");
    format!("Instruction: {one_line}\nLandmarks:")
}

/// The whole prompt text of `set` for `instruction`.
pub fn prompt_text(set: usize, instruction: &str) -> String {
    prompt_prefix(set) + &prompt_query(instruction)
}

/// The prompt of `set` with `{}` where the instruction goes (the `prompt_template` field of
/// the VELMA file).
pub fn prompt_template(set: usize) -> String {
    prompt_text(set, "{}")
}

/// 64-bit FNV-1a: a stable hash (std's hasher may change between Rust releases), for cache
/// keys and the prompt-set choice.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Which prompt set an instruction gets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PromptChoice {
    /// One of the 10, fixed by a hash of the instruction text.
    ByInstruction,
    /// Always this one (0..10).
    Fixed(usize),
}

impl PromptChoice {
    pub fn set_for(self, instruction: &str) -> usize {
        match self {
            PromptChoice::ByInstruction => {
                (fnv1a64(instruction.trim().as_bytes()) % PROMPT_SETS.len() as u64) as usize
            }
            PromptChoice::Fixed(k) => k % PROMPT_SETS.len(),
        }
    }
}
